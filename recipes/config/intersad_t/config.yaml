# InterSAD-T: the paper's Table II protocol on a fleet of dm-control bodies.
# Every value is overridable: python recipes/intersad_t.py body=walker train.iterations=4000
defaults:
  - _self_
  - body: cheetah    # cheetah | walker | hopper | quadruped | ant (Table I settings per body) | path/to/robot.xml
  - preset: full     # full (the protocol) | smoke (a < 1 minute end-to-end check)

seed: 0
run_dir: runs/intersad_t/${body.name}-${now:%Y%m%d-%H%M%S}  # pass run_dir=DIR again to resume; with -m, each
                       # job's is DIR/<job number> (hydra.sweep below)
progress: true
torch_threads: 1       # intra-op threads of torch (small networks: 1 is fastest)

env:                   # the fleet (components.registry.make_fleet -> intersad.fleet.make_fleet)
  body: cheetah        # set by the body preset: a shipped body's name or an MJCF file
  defect: null         # null: the body's shipped defect | a name in components/registry.py DEFECTS |
                       # a list of edits [{kind: actuator, field: gear, names: [bthigh], scale: 0.8}, ...]
  mass: density        # density: thicker limbs are heavier (the paper's physics) | settotalmass
  reset: paper         # paper: joints U(-0.1, 0.1) around nominal | dm_control: the suite's own
  control_timestep: null  # seconds per action; null: the body's default (components/bodies.py)
  obs_noise: 0.02      # set by the body preset (Table I)
  horizon: 10          # T
  tolerance: 0.0       # manufacturing spread: every system's defect parameters x (1 + U(-tol, tol)), normal ones too
  backend: fast        # fast (mujoco.batch.Batch, threaded) | reference (DMControlWrapper in a SerialEnv)
  nthread: null        # the fast backend's threads (null: every CPU this process may use); results do not depend on it

train:
  seeds: 1            # training seeds: a count (seed, seed+1, ...) or a list; tables pool them
  population: true     # the paper loop trains its seeds together, one batch (false: one after another)
  num_systems: 100     # training fleet
  anomaly_ratio: 0.0   # share of defective systems in the training fleet (test.anomaly_ratio: the test's)
  batch_size: 32       # B systems probed per iteration
  iterations: 4500     # set by the body preset
  warmup: 1000
  lr_model: 1.0e-3
  lr_policy: 1.0e-3
  grad_clip: 0.1
  checkpoint_every: 500
  select_every: 100    # label-free policy selection on the training fleet (0: keep the last policy)
  snapshot_every: 0    # iterations between weight snapshots for learning curves (recipes/figures.py; 0: none)
  log_every: 10

search:              # InterSAD-T's probe: an evolution strategy over open-loop probes (intersad/probe_search.py)
  initial: 24          # uniform random sequences scored first (their best is RS-selected)
  generations: 40       # 20 -> 40 on cheetah with proxy.parts: thick .942 -> .964, single-part defects .890 -> .917 (docs/results.md)
  population: 12       # children per generation
  elites: 4            # best sequences so far that are mutated
  mutation_std: 0.2
  finalists: 8         # the best sequences (and the initial draw's best, for RS-selected) re-scored on
                       # proxy.validation fresh proxies; the probe: the best mean score (0: the best score)

proxy:               # the search's label-free objective (intersad/sensitivity.py): mean ROC-AUC over kinds
  num_normal: 450      # nominal bodies, and `draws` random defects per kind (each element x U(low, high)),
  per_group: 50        # each carried by per_group identical bodies (450 + 50: the test's 10%)
  draws: 2
  radius: [0.95, 1.05] # every capsule radius (null: kind off)
  density: [0.8, 1.25] # every geom density
  gear: [0.85, 1.15]   # every actuator gear
  damping: [0.5, 2.0]  # every damped joint
  parts: 0.5          # weight of every single part's predicted visibility in the score, beside the kinds' mean
                       # (intersad.sensitivity.PartSensitivity: one actuator, joint or geom changed at a time; 0: off)
  part_systems: 32     # its paired nominal systems, and systems per part
  part_tail: 1.0       # its score: the mean over this share of the parts, the worst revealed (1: every part)
  detectors: [iforest]  # InterSAD-T's detector: the one of these that reads its probe best on the proxy
  readers: [iforest, ocsvm, knn]  # InterSAD-T's detector, chosen after the search: the one of these the proxy
                       # and its validators see read the probe found best (null: proxy.detectors' choice, made
                       # with the search); cheetah's, walker's and hopper's choose knn (docs/results.md)
  seed_offset: 100000  # proxy seed = seed_offset + training seed (apart from training and test fleets)
  validation: 2        # fresh proxies the finalists are re-scored on (proxy seed + 1000000 v, v = 1, 2...)
  surrogates: {iforest: batch_iforest}  # the detector fitted on the proxy in place of each of proxy.detectors:
                       # the same isolation forest in vectorised numpy, ~10x faster ({}: the detectors themselves)

workers: null          # processes scoring the search's candidates side by side (null: one per CPU; 1: in this
                       # process); a killed run leaves none behind, and the scores do not depend on it
ray:
  address: null        # score them as Ray tasks instead: a cluster's address, auto (the running one) or local

policy:              # the paper loop's (and DDPG's) policy: a short name and its arguments, or _target_
  name: mlp            # components/registry.py POLICIES
  hidden: [400, 300]

model:
  encoder: lstm        # lstm | gru | mlp | transformer, {name: gru, ...} or {_target_: my.Seq} (components/registry.py)
  decoder: lstm        # the same choices
  hidden: 32           # set by the body preset
  embed_dim: 16
  normalize_obs: true  # fit the encoder's fixed observation normaliser on the first training batch

sen:
  form: variance       # variance (the authors' code) | norm (the paper's sum_i ||u_i - u_c||)

replay:
  capacity: 1000000
  scratch_dir: null    # where the memmapped buffers live (null: <run_dir>/replay); checkpoints read them in place, so a resume keeps it

test:
  num_systems: 1000
  anomaly_ratio: 0.1
  repeats: 5
  seed: 1000
  defects: null        # null: env.defect; or a list of defects, one table each ("runs" in results.json)
  obs_noise: null      # null: env.obs_noise; or a list of noise levels, one table each (with defects: each pair)
  detector: iforest    # the paper loop's: a short name, {name: iforest, n_estimators: 300} or {_target_: ...}
                       # (InterSAD-T's is chosen on the proxy among proxy.readers; DDPG's: baselines.ddpg_detector)
  feature: response    # every method's: response (s_1..s_T, what the T actions led to) | state (s_0..s_{T-1},
                       # the paper's) | trajectory ((s_t, a_t) pairs); no embedding: InterSAD-T's probe has no encoder
  embedding: false     # true: the paper loop's rows also scored on their encoder's embedding ("supplementary")

diagnosis:             # what is wrong with the systems InterSAD-T flags (intersad/diagnosis.py): which part, which
  enabled: true        # kind, how much, label-free; a table per test defect on its first test fleet, measured
  num_systems: 8       # against the true defect (results.json "diagnosis"); systems per point of a cause's curve
  null_systems: 2000   # normal systems whose far tail calibrates the confidence

baselines:
  random: true         # RS-<detector> for each of baselines.detectors (shared and per-system random probing), RS-selected
  detectors: [iforest, lof, ocsvm, knn]  # the random-probing baselines' detectors
  paper_loop: true     # InterSAD-T (paper loop): the paper's SEN training, and its ablations
  proxy_selected: true  # InterSAD-T (paper loop, proxy-selected): the same training's snapshot (train.select_every)
                       # that scores best on the search's sensitivity proxy, a row of its own
  ablations: []        # [sen, erm]: the paper loop w/o SEN and w/o ERM too (RQ3; recipes/figures.py figure=rq3)
  ddpg: true
  ddpg_detector: iforest
  ddpg_iterations: 60  # B*T frames each
  ddpg_updates: 100    # gradient steps per iteration (Lillicrap's one per frame is ~10x slower here)
  ddpg_checkpoint_every: 10  # DDPG iterations between checkpoints (a killed run resumes from the last)

logger:
  backend: wandb       # wandb | csv | none
  mode: offline        # offline (no network) | online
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
