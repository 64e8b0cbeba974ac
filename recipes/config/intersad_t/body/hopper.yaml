# @package _global_
# Not in the paper; sized like the walker.
# The body's Table I settings, written into the keys they set; each stays overridable (env.obs_noise=...).
body:
  name: hopper
env:
  body: hopper
  obs_noise: 0.05
model:
  hidden: 32          # the encoder's and decoder's LSTM width H
  embed_dim: 14       # d per step (the paper's D = T x d)
train:
  iterations: 2000
  warmup: 500
# The proxy's ranges, calibrated so that random sequences reveal each kind at a median ROC-AUC of ~.7:
# config.yaml's generic ranges widened on a log scale by 4.5 / 1.8 / 1.25 / 3.5 (radius / density / gear /
# damping), read off python benchmarks/calibrate_proxy.py --body hopper (docs/results.md, "A calibrated proxy").
proxy:
  radius: [0.794, 1.245]
  density: [0.669, 1.494]
  gear: [0.816, 1.191]
  damping: [0.088, 11.31]
