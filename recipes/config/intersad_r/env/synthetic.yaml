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
  feature: reward_deviation  # each page's clicks less the user's median over the pages not blank (a blank
                     # page keeps its clicks): a faked click is the only deviation (docs/results.md,
                     # The deviation off the blank pages)
  blank_every: 2     # every 2nd page shows nothing these users want (action 0): a faked click up shows there
                     # without noise (docs/results.md, Blank pages)
  gains: [0.3, 0.35, 0.4, 0.45, 0.5, 0.55, 0.6, 0.65, 0.7, 0.75, 0.8, 0.85, 0.9, 0.95, 1.0]
                     # the pages between at the gain under which normal users click alike page after page,
                     # mid-band, where a faked click fewer shows too (docs/results.md, Probe gain)
sen:
  relative_floor: 1.0e-2  # = relative_eps: a page nobody clicks scores 1 (docs/results.md, InterSAD-R)
train:                    # and a closer reward model than VirtualTaobao's, trained longer
  lr_model: 1.0e-3
  iterations: 2000
  batch_size: 128         # SEN's spread over 128 users a step, not 32: they respond more alike (docs/results.md)
