# @package _global_
# The built-in synthetic users (components/users/synthetic.py): no files needed.
env:
  name: synthetic
  kind: users
  simulator: synthetic   # components/registry.py USERS, or {_target_: my.UsersEnv}
  weights_dir: null
  obs_noise: 0.0
  horizon: 10
  search: false          # InterSAD-R (search) off: an open-loop probe cannot read a user's profile
  explore_std: 0.5       # training-probe exploration (InterSAD-R learns what makes users respond)
  anomaly_name: fake_click_ratio
  anomaly_strengths: [0.005, 0.01, 0.015]
test:
  feature: reward_deviation  # each page's clicks less the user's median: AP 2-4x the raw clicks' (docs/results.md)
  blank_every: 2     # every 2nd page shows nothing these users want (action 0): a faked click up shows without noise (docs/results.md)
sen:
  relative_floor: 1.0e-2  # = relative_eps: a page nobody clicks scores 1 (docs/results.md, InterSAD-R)
train:                    # and a closer reward model than VirtualTaobao's, trained longer
  lr_model: 1.0e-3
  iterations: 2000
  batch_size: 128         # SEN's spread over 128 users a step, not 32: they respond more alike (docs/results.md)
