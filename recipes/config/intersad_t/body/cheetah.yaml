# @package _global_
# HalfCheetah in the paper (dm_control cheetah). Table I: D = 160 (T x 16), LSTM 32, noise 0.02.
# The body's Table I settings, written into the keys they set; each stays overridable (env.obs_noise=...).
body:
  name: cheetah
env:
  body: cheetah
  obs_noise: 0.02
model:
  hidden: 32          # the encoder's and decoder's LSTM width H
  embed_dim: 16       # d per step (the paper's D = T x d)
train:
  iterations: 4500
  warmup: 1000
# The proxy's ranges, calibrated so that random sequences reveal each kind at a median ROC-AUC of ~.7:
# config.yaml's generic ranges widened on a log scale by 4 / 1.5 / 1 / 0.5 (radius / density / gear /
# damping), read off python benchmarks/calibrate_proxy.py --body cheetah (docs/results.md, "A calibrated proxy").
proxy:
  radius: [0.815, 1.216]
  density: [0.715, 1.40]
  gear: [0.85, 1.15]
  damping: [0.707, 1.414]
