"""Find fake-clicking users among the built-in synthetic recommender users (InterSAD-R's setting).

    python examples/users_synthetic.py                      # the paper's sizes: 10,000 test users, 1% fake clickers
    python examples/users_synthetic.py --fake-click-ratio 0.005
    python examples/users_synthetic.py --small              # seconds: sizes for a check, not for results

Reads top to bottom: a fleet of normal users (none fakes a click), a probe searched on them for
the reward's signal-to-noise (label-free: how far the typical user's clicks on a page stand above
how much users differ; a fake clicker adds clicks, so it stands out where normal users agree),
then the test protocol: fresh test fleets of which 1% fake clicks on a share of the items shown,
each probed once with every method's probe, their clicks per page scored by a one-class SVM,
ROC-AUC / AP / precision@n against the hidden labels. The searched probe is open loop (the same
pages for every user, whatever their profile); RS-selected is the best of the search's initial
random probes, and "random probe" a fresh random one per test fleet (the RR baseline).

An open-loop probe cannot read a user's profile, and on these users the search does not beat
random probing (the default sizes, here: ROC-AUC .69 searched, .71 RS-selected, .72 random; AP
.18 / .28 / .28; README, "InterSAD-R (search)"). InterSAD-R proper trains a policy that reads
each user's state: ``python recipes/intersad_r.py``.
"""

import argparse
import time

import intersad
from components import registry  # the user simulators (the face's make_fleet builds robot fleets)
from intersad.probes import SharedRandomSequence

parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
parser.add_argument("--train-users", type=int, default=1000, help="normal users the probe is searched on")
parser.add_argument("--test-users", type=int, default=10_000, help="users in each test fleet")
parser.add_argument("--anomaly-ratio", type=float, default=0.01, help="share of fake clickers in a test fleet")
parser.add_argument("--fake-click-ratio", type=float, default=0.015,
                    help="share of a probe's items each fake clicker fakes (.005 / .01 / .015: 1 / 2 / 3 pages)")
parser.add_argument("--horizon", type=int, default=10, help="T, pages shown to each user")
parser.add_argument("--repeats", type=int, default=5, help="test fleets")
parser.add_argument("--detector", default="ocsvm", help="a detector's short name (iforest, lof, ocsvm...)")
parser.add_argument("--seed", type=int, default=0)
parser.add_argument("--small", action="store_true", help="tiny sizes, for a check that it runs (CI)")
args = parser.parse_args()

if args.small:  # 10 fake clickers in each of 2 test fleets of 500 users
    args.train_users, args.test_users, args.anomaly_ratio, args.repeats = 200, 500, 0.02, 2
    schedule = intersad.SearchSchedule(initial=4, generations=1, population=3, elites=2, finalists=0)
else:  # recipes/config/intersad_r/config.yaml's search
    schedule = intersad.SearchSchedule(initial=24, generations=20, population=12, elites=4, finalists=0)
started = time.perf_counter()
env = {"kind": "users", "simulator": "synthetic", "horizon": args.horizon, "obs_noise": 0.0}


def users(num: int, anomaly_ratio: float, seed: int):
    """A fleet of ``num`` synthetic users, ``anomaly_ratio`` of them fake clickers, all probed at once."""
    return registry.make_systems(env, num_systems=num, anomaly_ratio=anomaly_ratio, strength=args.fake_click_ratio,
                                 seed=seed)


# 1. Normal users only: what the probe is searched on. No label, no fake click is ever read here.
normal = users(args.train_users, 0.0, args.seed)
action_dim = normal.action_spec.shape[-1]
print(f"{args.train_users} normal users; a page is a {action_dim}-d action, its reward the clicks on it")

# 2. The probe search (InterSAD-T's evolution strategy over open-loop page sequences) for the
#    clicks' signal-to-noise over the normal users.
signal_to_noise = intersad.SignalToNoise(normal, feature="reward", seed=args.seed)
found = intersad.search_probe(signal_to_noise, args.horizon, action_dim, schedule=schedule, seed=args.seed,
                              progress=not args.small)
print(f"probe searched: signal-to-noise {found.score:.4g} (the best initial random probe: "
      f"{found.rs_selected_score:.4g})")

# 3. The test protocol: every method on the same fresh test fleets (seeds 1000, 1001, ...).
detector = intersad.detector(args.detector)
methods = [
    intersad.Method("searched probe", found.probe, detector, feature="reward"),
    intersad.Method("RS-selected", found.rs_selected, detector, feature="reward"),
    intersad.Method("random probe", lambda repeat: SharedRandomSequence(args.horizon, action_dim, seed=repeat),
                    detector, feature="reward"),
]
results = intersad.evaluate(methods, lambda seed: users(args.test_users, args.anomaly_ratio, seed),
                            repeats=args.repeats, seed=1000, progress=not args.small)

print(f"{args.repeats} test fleets of {args.test_users} users, {args.anomaly_ratio:.0%} fake clickers "
      f"(fake-click ratio {args.fake_click_ratio}), scored by {args.detector} on the clicks per page:")
for name, r in results.items():
    s = r["summary"]
    print(f"{name:>15}: roc_auc={s['roc_auc_mean']:.3f} ap={s['ap_mean']:.3f} "
          f"precision_at_n={s['precision_at_n_mean']:.3f} (roc_auc std {s['roc_auc_std']:.3f})")
print(f"({time.perf_counter() - started:.0f} s)")
