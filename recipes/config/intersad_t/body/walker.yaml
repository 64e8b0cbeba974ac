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
