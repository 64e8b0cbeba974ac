# @package _global_
# An end-to-end check in well under a minute: every method runs, nothing is meant to be accurate.
train:
  num_systems: 40
  batch_size: 16
  iterations: 20
  warmup: 5
  checkpoint_every: 10
  select_every: 5
test:
  num_systems: 100
  repeats: 2
baselines:
  ddpg_iterations: 3
  ddpg_updates: 5
  ddpg_checkpoint_every: 1
logger:
  backend: csv
progress: false
search:
  initial: 4
  generations: 1
  population: 3
  elites: 2
  finalists: 2
proxy:
  num_normal: 60
  per_group: 10
  draws: 1
  validation: 1
  part_systems: 4
diagnosis:
  num_systems: 1
  null_systems: 200
workers: 1             # in this process: worker start-up (importing torch) would outlast the search
