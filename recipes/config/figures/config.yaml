# The paper's figures (RQ4, RQ5) and a detectability curve: python recipes/figures.py figure=rq4 body=cheetah
figure: rq4            # rq2 | rq3 | rq4 | rq5_T | rq5_D | detectability
body: cheetah          # any body preset of intersad_t.py
run_dir: runs/figures/${figure}-${body}-${now:%Y%m%d-%H%M%S}  # pass run_dir=DIR again to finish a sweep
progress: true
recipe: []             # overrides every task passes to intersad_t.py, e.g. [preset=smoke] or [train.seeds=4]

ray:
  address: null        # null: a local Ray instance, one task per core | auto | ray://HOST:10001 (a cluster)
  num_cpus: null       # the local instance's task slots (null: every core this process may use)

snapshots:             # rq2, rq3: the paper loop's weights every `every` iterations, each on `repeats` test fleets
  every: 100
  repeats: 3
  normal: 200          # rq2: the normal systems whose embedding spread is measured
rq4:                   # ROC-AUC against the test fleets' observation noise (one training at the body's noise)
  obs_noise: [0.0, 0.02, 0.05, 0.1, 0.2]
rq5_T:                 # ... against the probe length T (one training per T)
  horizons: [1, 2, 3, 4, 5, 6, 7, 8, 9, 10]
rq5_D:                 # ... against the paper loop's embedding size D = T x d (one training per D)
  horizon: 10
  embed_sizes: [80, 160, 240]
detectability:         # ... against the defect's strength (one training; the test fleets carry each strength)
  radius: [1.0, 1.025, 1.05, 1.075, 1.1, 1.15, 1.2]   # the body's shipped thick limbs: radius x value
  gear: [1.0, 0.95, 0.9, 0.85, 0.8, 0.7]               # every actuator's gear x value

hydra:
  run:
    dir: ${run_dir}
  job:
    chdir: false
