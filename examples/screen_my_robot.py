"""Screen a fleet of your own robot for a defect, with a probe searched on the nominal robot alone.

    python examples/screen_my_robot.py                      # a two-link arm shipped below
    python examples/screen_my_robot.py --robot r.xml --defect "[{kind: actuator, field: gear, names: [m], scale: 0.8}]"
    python examples/screen_my_robot.py --small              # seconds: sizes for a check, not for results

Reads top to bottom: the robot (an MJCF file; every actuator needs a ctrlrange), the defect of one
part that the screened fleet may carry, a normal training fleet, the probe search (InterSAD-T's:
an evolution strategy for the sensitivity proxy, which perturbs the nominal robot at random, so no
defective robot or label is needed), and the screening of a fleet of which 10% carry the defect:
``scores.csv`` and ``ranking.png`` in ``--out``, the top ranks and ROC-AUC / AP / precision@n.
"""

import argparse
import time
from pathlib import Path

import yaml

import intersad

# A two-link arm hanging from a shoulder: the robot used when --robot is not given.
ARM = """<mujoco model="arm">
  <option timestep="0.01"/>
  <worldbody>
    <body name="upper">
      <joint name="shoulder" type="hinge" axis="0 1 0" damping="0.1"/>
      <geom name="upper_geom" type="capsule" fromto="0 0 0 0 0 -0.3" size="0.04"/>
      <body name="lower" pos="0 0 -0.3">
        <joint name="elbow" type="hinge" axis="0 1 0" damping="0.1"/>
        <geom name="lower_geom" type="capsule" fromto="0 0 0 0 0 -0.3" size="0.03" density="1000"/>
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor name="shoulder_motor" joint="shoulder" gear="5" ctrlrange="-1 1"/>
    <motor name="elbow_motor" joint="elbow" gear="5" ctrlrange="-1 1"/>
  </actuator>
</mujoco>
"""
# The arm's defect: a forearm twice as heavy (one part, one edit; the list of edits env.defect takes).
HEAVY_FOREARM = "[{kind: geom, field: density, names: [lower_geom], scale: 2.0}]"

parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
parser.add_argument("--robot", help="an MJCF file (default: the two-link arm above, written into --out)")
parser.add_argument("--defect", default=HEAVY_FOREARM, help="a list of edits {kind, field, names, "
                    "value|add|scale} in YAML, or a shipped defect's name (default: the arm's heavy forearm)")
parser.add_argument("--out", default="screen_my_robot", help="where scores.csv and ranking.png go")
parser.add_argument("--systems", type=int, default=1000, help="robots in the screened fleet")
parser.add_argument("--anomaly-ratio", type=float, default=0.1, help="share of them that carry the defect")
parser.add_argument("--train-systems", type=int, default=100, help="robots in the normal training fleet")
parser.add_argument("--horizon", type=int, default=10, help="T, the probe's steps")
parser.add_argument("--obs-noise", type=float, default=0.02, help="observation noise (std)")
parser.add_argument("--seed", type=int, default=0)
parser.add_argument("--small", action="store_true", help="tiny sizes, for a check that it runs (CI)")
args = parser.parse_args()

# Sizes: the recipe's defaults (recipes/config/intersad_t/config.yaml), or tiny ones with --small.
if args.small:
    args.systems, args.train_systems = 40, 20
    proxy_sizes = dict(num_normal=20, per_group=5, draws=1)
    schedule = intersad.SearchSchedule(initial=4, generations=1, population=3, elites=2, finalists=0)
    validation = 0
else:
    proxy_sizes = dict(num_normal=450, per_group=50, draws=2)
    schedule = intersad.SearchSchedule(initial=24, generations=20, population=12, elites=4, finalists=8)
    validation = 2  # fresh proxies the finalists are re-scored on
started = time.perf_counter()
out = Path(args.out)
out.mkdir(parents=True, exist_ok=True)

# 1. The robot, and the defect of one part the screened fleet may carry.
robot_path = Path(args.robot) if args.robot else out / "arm.xml"
if not args.robot:
    robot_path.write_text(ARM)
robot = intersad.body(str(robot_path))
defect = intersad.defect(yaml.safe_load(args.defect))
print(f"robot {robot.name!r} ({robot_path}): {robot.obs_dim} observations, {robot.action_dim} actuators; "
      f"defect {defect}")

# 2. A normal training fleet: the robots as built, none defective. The defect is compiled on it
#    all the same, so a defect the robot cannot take is refused here, before any search.
settings = dict(horizon=args.horizon, obs_noise=args.obs_noise)
normal = intersad.make_fleet({"body": robot, "defect": defect}, num_systems=args.train_systems, anomaly_ratio=0.0,
                             seed=args.seed, **settings)
print(f"normal training fleet: {normal.num_systems} robots, T={normal.horizon}")

# 3. The probe search, label-free: its objective is the sensitivity proxy, how well an iForest finds
#    random perturbations (radii, densities, gears, dampings) of the nominal robot among nominal ones.
#    BatchIForest is fitted in iForest's place on the proxy: the same kind of detector, ~10x faster.
detectors = {"iforest": intersad.detector("iforest")}


def proxy(fresh: int = 0):
    return intersad.SensitivityProxy(robot, **proxy_sizes, detectors=detectors, feature="response",
                                     surrogates={"iforest": intersad.detector("batch_iforest")},
                                     seed=100_000 + args.seed + 1_000_000 * fresh, **settings)


found = intersad.search_probe(proxy(), args.horizon, robot.action_dim, schedule=schedule, seed=args.seed,
                              validators=[proxy(v) for v in range(1, 1 + validation)], progress=not args.small)
print(f"probe searched: sensitivity {found.score:.3f} (the best initial random probe: {found.rs_selected_score:.3f}), "
      f"read by {found.detector}")

# 4. Screening: a new fleet of the robot, args.anomaly_ratio of it defective, every robot probed once
#    with the searched probe and scored by the detector the search chose (fitted on this fleet).
fleet = intersad.make_fleet({"body": robot, "defect": defect}, num_systems=args.systems,
                            anomaly_ratio=args.anomaly_ratio, seed=args.seed + 1000, **settings)
# the names give away the truth, for reading the printout only: the screening never reads names or labels
# (the labels are read for the metrics after the ranking)
names = [f"{'defective' if bad else 'robot'}{i:04d}" for i, bad in enumerate(fleet.labels.tolist())]
method = intersad.Method("searched probe", found.probe, intersad.detector(found.detector), feature="response")
result = intersad.screen(fleet, method, out, names=names, labels=fleet.labels.tolist(), seed=args.seed, top_k=10)

print(f"{fleet.num_systems} robots screened ({int(fleet.labels.sum())} defective); "
      f"wrote {out / 'scores.csv'} and {out / 'ranking.png'}")
for name, score, rank in result["top"]:
    print(f"{rank:>5}  {name}  {score:.4g}")
metrics = result["metrics"]
print(f"roc_auc={metrics['roc_auc']:.3f} ap={metrics['ap']:.3f} precision_at_n={metrics['precision_at_n']:.3f} "
      f"({time.perf_counter() - started:.0f} s)")
