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
