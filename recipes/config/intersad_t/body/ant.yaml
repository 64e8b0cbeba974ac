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
search:
  generations: 60     # 80 coordinates (10 steps x 8 actuators); 20 -> 40 -> 60: .966 -> .979 -> .985 over 4 seeds (docs/results.md, Table II)
# The proxy's ranges, calibrated so that random sequences reveal each kind at a median ROC-AUC of ~.7:
# config.yaml's generic ranges widened on a log scale by 4 / 1.3 / 1 / 0.75 (radius / density / gear /
# damping), read off python benchmarks/calibrate_proxy.py --body ant (docs/results.md, "A calibrated proxy").
proxy:
  readers: null       # iForest, the search's: the reader's choice is not measured on ant yet (docs/results.md)
  radius: [0.815, 1.216]
  density: [0.748, 1.337]
  gear: [0.85, 1.15]
  damping: [0.595, 1.68]
