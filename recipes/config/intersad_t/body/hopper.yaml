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
