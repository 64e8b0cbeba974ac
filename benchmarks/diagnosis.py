"""How well ``intersad.diagnosis`` names what is wrong, on every shipped defect of a body.

    python benchmarks/diagnosis.py --body cheetah --root runs/cheetah     # the probes of a recipe run
    python benchmarks/diagnosis.py --body hopper                          # one uniform random probe (seed 0)

For each probe (a recipe run's ``checkpoints/intersad_t/seed<S>/checkpoint.pt``, every seed; without
``--root``, one uniform random sequence under the body preset's settings) it builds the ``Diagnosis``
of the probe once (``--diagnosis-probe random``: of a uniform random probe of its own, seeded by
the training seed, the fleet probed again with it), then for each shipped defect of the body (its
thick defect, its unseen and its single-part defects) probes a test fleet (``--systems``, 10%
defective, seeded ``--fleet-seed``), screens it with the probe's detector
(``intersad.screening.fit_and_flag``) and diagnoses

- the truly defective systems as one group: the right kind top-1 and top-3 (for single-part
  defects: the right kind *and* element), and the top cause's change within 30% of the true one;
- each truly defective system alone: the right kind and element within its top 3;
- the normal systems the detector flagged by mistake: the share diagnosed "no single cause".

Labels and the true defect are read here to measure; the diagnosis never sees them. Prints a
markdown table per probe, the summary over defects and probes, the seconds to build a probe's
diagnosis and to screen and diagnose one fleet, and a last JSON line.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import torch
from omegaconf import OmegaConf

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from components import registry  # noqa: E402
from components.cli import PROBE_SETTINGS, checkpoint_method  # noqa: E402
from intersad.checkpoint import load_checkpoint  # noqa: E402
from intersad.diagnosis import Diagnosis, measure, random_probe, summary, table, true_cause  # noqa: E402
from intersad.evaluation import Method  # noqa: E402


def shipped(body: str) -> list:
    """The body's thick defect, then its unseen and single-part defects: ``[(set, defect)]``."""
    out = [("thick", d) for d in registry.defects.THICK if d.name == f"thick_{body}"]
    for name, named in registry.DEFECT_SETS.items():
        out += [(name, d) for b, d in named.values() if b == body]
    return out


def probes(body: str, root: str | None) -> list[tuple[str, Method, dict]]:
    """``[(label, method, env)]``: every seed's checkpoint of a run, or a uniform random sequence."""
    if root is None:
        preset = OmegaConf.load(REPO / f"recipes/config/intersad_t/body/{body}.yaml")
        env = OmegaConf.to_container(OmegaConf.merge(OmegaConf.load(REPO / "recipes/config/intersad_t/config.yaml").env,
                                                     preset.get("env", {})), resolve=True)
        sequence = random_probe(env["horizon"], registry.body(body).action_dim, seed=0)
        return [("random", Method("random", sequence, registry.build("detector", "iforest"), "response"), env)]
    found = sorted(Path(root).glob("checkpoints/intersad_t/seed*/checkpoint.pt"))
    if not found:
        raise SystemExit(f"--root={root}: no checkpoints/intersad_t/seed<S>/checkpoint.pt in it")
    states = [(path.parent.name, load_checkpoint(path)) for path in found]  # data only, checked before use
    return [(label, checkpoint_method(state), state["config"]["env"]) for label, state in states]


def measure_body(body: str, label: str, method: Method, env: dict, num_systems: int, fleet_seed: int,
                 small: bool = False, own_probe: bool = False, seed: int = 0) -> list[dict]:
    """``intersad.diagnosis.measure`` on every shipped defect of ``body``: systems flagged by
    ``method``, diagnosed under a random probe of the diagnosis's own (``own_probe``, drawn from
    ``seed``) or under ``method``'s."""
    settings = {k: env[k] for k in PROBE_SETTINGS if k in env}  # the probe's, as intersad screen runs it
    if small:
        settings.update(num_systems=1, num_normal=16, null_systems=100)
    nominal = registry.body(body)
    start = time.perf_counter()
    diagnosing = random_probe(env["horizon"], nominal.action_dim, seed) if own_probe else method.policy(0)
    diagnosis = Diagnosis(nominal, diagnosing, feature=method.feature, encoder=method.encoder, seed=seed, **settings)
    built = time.perf_counter() - start
    rows = []
    for which, defect in shipped(body):
        fleet = registry.make_fleet(env, defect=defect, num_systems=num_systems, anomaly_ratio=0.1, seed=fleet_seed)
        row = measure(diagnosis, method, fleet, true_cause(nominal, defect), which == "single_part", seed=fleet_seed)
        rows.append(dict(defect=defect.name, seed=label, set=which, built=built, **row))
    return rows


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--body", required=True, choices=sorted(registry.BODIES))
    parser.add_argument("--root", default=None, help="a recipe run's directory, whose every seed's probe is measured "
                        "(default: one uniform random sequence)")
    parser.add_argument("--systems", type=int, default=1000, help="systems per test fleet (10%% defective)")
    parser.add_argument("--fleet-seed", type=int, default=1000, help="the test fleets' seed (the recipe's test.seed)")
    parser.add_argument("--small", action="store_true", help="tiny curves and calibration, for a check that it runs")
    parser.add_argument("--diagnosis-probe", choices=("detection", "random"), default="detection",
                        help="diagnose under the probe that flagged the systems (what intersad screen --diagnose "
                        "and the recipe do; the default) or under a uniform random probe of its own, seeded by "
                        "the training seed")
    args = parser.parse_args(argv)
    if args.systems < 20:
        parser.error(f"--systems={args.systems}: needs >= 20 (10% of them defective)")
    torch.set_num_threads(1)
    rows = []
    for label, method, env in probes(args.body, args.root):
        seed = int(label[4:]) if label.startswith("seed") else 0
        found = measure_body(args.body, label, method, env, args.systems, args.fleet_seed, args.small,
                             own_probe=args.diagnosis_probe == "random", seed=seed)
        print(f"\n{args.body}, probe {label}: its diagnosis built in {found[0]['built']:.1f} s; a fleet of "
              f"{args.systems} screened and its flagged diagnosed in <= {max(r['seconds'] for r in found):.1f} s\n")
        print(table(found), flush=True)
        rows += found
    out = {**summary(rows), "build_seconds_max": max(r["built"] for r in rows),
           "screen_and_diagnose_seconds_max": max(r["seconds"] for r in rows)}
    print("\n" + " ".join(f"{k}={v:.3f}" if isinstance(v, float) else f"{k}={v}" for k, v in out.items()))
    print(json.dumps(dict(body=args.body, root=args.root, diagnosis_probe=args.diagnosis_probe, summary=out,
                          rows=rows)))
    return out


if __name__ == "__main__":
    main()
