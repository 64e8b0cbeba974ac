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
  feature: reward     # the raw clicks: with blank pages a user's median over the probe is no longer its level
  blank_every: 3     # every 3rd page shows nothing these users want (action 0): a faked click up shows there
                     # without noise: AP 1.4-3x, ROC-AUC level or up (docs/results.md, Blank pages)
sen:
  relative_floor: 1.0e-2  # = relative_eps: a page nobody clicks scores 1 (docs/results.md, InterSAD-R)
train:                    # and a closer reward model than VirtualTaobao's, trained longer
  lr_model: 1.0e-3
  iterations: 2000
  batch_size: 128         # SEN's spread over 128 users a step, not 32: they respond more alike (docs/results.md)
