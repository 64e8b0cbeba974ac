# @package _global_
# An end-to-end check in well under a minute: every method runs, nothing is meant to be accurate.
train:
  num_systems: 100
  batch_size: 16
  iterations: 20
  warmup: 5
  checkpoint_every: 10
test:
  num_systems: 300
  anomaly_ratio: 0.03
  repeats: 2
search:
  initial: 4
  generations: 1
  population: 3
  elites: 2
baselines:
  rra_rounds: 3
logger:
  backend: csv
progress: false
