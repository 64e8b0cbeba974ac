# @package _global_
# VirtualTaobao (Shi et al., AAAI 2019): env.weights_dir=DIR holding its three model files.
env:
  name: virtualtaobao
  kind: users
  simulator: virtualtaobao   # components/registry.py USERS, or {_target_: my.UsersEnv}
  weights_dir: ???
  obs_noise: 0.0
  horizon: 10
  search: false          # InterSAD-R (search) off: an open-loop probe cannot read a user's profile
  explore_std: 0.1       # training-probe exploration (InterSAD-R learns what makes users respond)
  anomaly_name: fake_click_ratio
  anomaly_strengths: [0.005, 0.01, 0.015]
train:
  candidates: 4          # some initialisations end where users barely click: keep the best of 4 (docs/results.md)
