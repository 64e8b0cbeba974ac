# @package _global_
# Ant in the paper (dm_control's Ant MJCF on a floor). Table I: D = 180 (T x 18), LSTM 64, noise 0.04.
# The body's Table I settings, written into the keys they set; each stays overridable (env.obs_noise=...).
body:
  name: ant
env:
  body: ant
  obs_noise: 0.04
model:
  hidden: 64          # the encoder's and decoder's LSTM width H
  embed_dim: 18       # d per step (the paper's D = T x d)
train:
  iterations: 1000
  warmup: 300
