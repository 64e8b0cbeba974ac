# The built-in synthetic users (components/users/synthetic.py): no files needed.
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
