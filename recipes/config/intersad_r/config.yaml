# InterSAD-R: the paper's Table III protocol (reward-anomalous systems).
# python recipes/intersad_r.py env=virtualtaobao env.weights_dir=DIR
defaults:
  - _self_
  - env: synthetic   # synthetic (built in) | virtualtaobao (needs env.weights_dir) | cheetah_reward (a robot fleet)
  - preset: full

seed: 0
run_dir: runs/intersad_r/${env.name}-${now:%Y%m%d-%H%M%S}  # pass run_dir=DIR again to resume; with -m, each
                       # job's is DIR/<job number> (hydra.sweep below)
progress: true
torch_threads: 1       # intra-op threads of torch (small networks: 1 is fastest)

anomaly:             # swept: one results table per value
  name: ${env.anomaly_name}
  strengths: ${env.anomaly_strengths}

train:
  seeds: 1            # training seeds: a count (seed, seed+1, ...) or a list; tables pool them
  candidates: 1       # models trained per seed and variant; the one whose reward stands out most is kept (label-free)
  num_systems: 1000  # training fleet, normal systems only
  batch_size: 32
  iterations: 1000
  warmup: 200
  lr_model: 1.0e-4   # the authors' InterSAD-R learning rate
  lr_policy: 1.0e-3
  grad_clip: 0.1
  explore_std: ${env.explore_std}  # Gaussian noise on the training probes' actions (SEN uses the noise-free ones)
  checkpoint_every: 250
  select_every: 0    # iterations between label-free policy selections: the reward's signal-to-noise (0: the last policy)
  snapshot_every: 0  # iterations between weight snapshots for learning curves (0: none)
  log_every: 10

policy:              # a short name and its arguments (components/registry.py POLICIES), or _target_
  name: mlp
  hidden: [400, 300]

model:
  encoder: lstm      # lstm | gru | mlp | transformer, {name: gru, ...} or {_target_: my.Seq} (components/registry.py)
  decoder: lstm      # the reward decoder's sequence model: the same choices
  hidden: 64
  embed_dim: 16
  reward_hidden: 256  # the reward decoder's LSTM (the authors': 256)

sen:
  form: relative     # relative ((var + floor) / (mean^2 + eps): a probe nobody responds to is not neutral) | variance | norm
  target: reward     # reward (SEN on the predicted reward, as the authors' code did) | embedding
  relative_eps: 1.0e-2  # form=relative: eps in squared reward units
  relative_floor: 0.0   # form=relative: floor, ditto (> 0: a step nobody responds to is not neutral either; per env)

replay:
  capacity: 1000000
  scratch_dir: null    # where the memmapped buffers live (null: <run_dir>/replay); checkpoints read them in place, so a resume keeps it

test:
  num_systems: 10000
  anomaly_ratio: 0.01
  repeats: 5
  seed: 1000
  detector: ocsvm    # InterSAD-R's, on the reward sequence as the authors: a short name, {name: ..., args} or {_target_: ...}
  blank_every: 0     # > 0: every blank_every-th page of the trained probes is the action 0 (intersad.probes.BlankPages); per env
  gains: [1.0]       # the trained probes' actions times a gain in (0, 1]; several: the one normal users answer most
                     # steadily (intersad.steadiness, label-free; per env)
  feature: reward      # reward (the sequence, as the authors) | reward_deviation (less each system's median; per env)

search:              # InterSAD-R (search)'s probe: InterSAD-T's evolution strategy (intersad/probe_search.py)
  initial: 24          # uniform random sequences scored first
  generations: 20
  population: 12       # children per generation
  elites: 4            # best sequences so far that are mutated
  mutation_std: 0.2    # (no finalists re-scored: the objective reads the whole normal training fleet)

baselines:
  search: ${env.search}  # InterSAD-R (search): set by the env (robot fleets: true; users: false)
  random: true       # RR-<detector> for each of baselines.detectors
  detectors: [iforest, lof, ocsvm]
  rra: true
  rra_rounds: 20     # RRA's pull budget: rounds of one pull per system
  ablations: [sen]   # InterSAD-R w/o SEN

logger:
  backend: wandb
  mode: offline
  project: intersad

hydra:
  run:
    dir: ${run_dir}
  sweep:               # -m: each job runs in <run_dir>/<job number>, its run_dir (intersad compare <run_dir>)
    dir: ${run_dir}
    subdir: ${hydra.job.num}
  job:
    chdir: false
  job_logging:
    loggers:
      absl:            # dm_control's INFO lines as the recipe imports it (its renderer, MuJoCo's version)
        level: WARNING
