# @package _global_
# Walker2D in the paper (dm_control walker). Table I: D = 140 (T x 14), LSTM 32, noise 0.05.
# The body's Table I settings, written into the keys they set; each stays overridable (env.obs_noise=...).
body:
  name: walker
env:
  body: walker
  obs_noise: 0.05
model:
  hidden: 32          # the encoder's and decoder's LSTM width H
  embed_dim: 14       # d per step (the paper's D = T x d)
train:
  iterations: 4000
  warmup: 1000
# The proxy's ranges, calibrated so that random sequences reveal each kind at a median ROC-AUC of ~.7:
# config.yaml's generic ranges widened on a log scale by 2.7 / 1.4 / 1.1 / 2.3 (radius / density / gear /
# damping), read off python benchmarks/calibrate_proxy.py --body walker (docs/results.md, "A calibrated proxy").
proxy:
  radius: [0.871, 1.141]
  density: [0.732, 1.367]
  gear: [0.836, 1.166]
  damping: [0.203, 4.92]
