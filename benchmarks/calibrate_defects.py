"""How visible a defect is to random probing: ROC-AUC of one shared random sequence, over many sequences.

    python benchmarks/calibrate_defects.py                                   # every defect of UNSEEN_DEFECTS
    python benchmarks/calibrate_defects.py --set single_part                 # the single-part defect set
    python benchmarks/calibrate_defects.py --defects weak_back_actuators_cheetah --sequences 8
    python benchmarks/calibrate_defects.py --body cheetah \\
        --defect '[{"kind": "actuator", "field": "gear", "names": ["bthigh"], "scale": 0.8}]'   # a candidate
    python benchmarks/calibrate_defects.py --defects thick_ant --systems 500 --sequences 3 --seed 0 \\
        --detector lof                                                       # a shipped thick defect, RS-LOF

For each defect and each sequence k: a test fleet of ``--systems`` systems, ``--anomaly-ratio`` of them
defective, at the body's observation noise (the recipes' body presets), seeded ``--seed + k``, with the
default control step and reset; every system is probed with ``SharedRandomSequence(T, action_dim,
seed=k)`` (the RS-iForest row of ``recipes/intersad_t.py``) and iForest (``--detector``: iforest, lof
or ocsvm) scores the recipe's feature (``--feature``, default ``response``: the states s_1..s_T).
``--defects`` also takes the bodies' shipped thick defects (``thick_cheetah``, ..., ``thick_ant``).
Prints one line per defect (median, best and worst ROC-AUC over the sequences); the last line is a
JSON object with every sequence's ROC-AUC.

This is how the defect sets of ``components/defects.py`` were calibrated: each unseen defect's median
sits in .6-.8, each single-part defect's in .60-.75 with a best >= .80: visible to a lucky random
probe but far from trivial.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import torch
from omegaconf import OmegaConf
from sklearn.metrics import roc_auc_score

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from components import registry  # noqa: E402
from components.registry import DEFAULT_DEFECT, DEFECT_SETS, DEFECTS  # noqa: E402
from intersad import keys  # noqa: E402
from intersad.defect_edits import Defect, defect_from_config  # noqa: E402
from intersad.evaluation import Method, probe, score  # noqa: E402
from intersad.probes import SharedRandomSequence  # noqa: E402

BODY_PRESETS = Path(__file__).resolve().parents[1] / "recipes" / "config" / "intersad_t" / "body"


def preset_obs_noise(body: str) -> float | None:
    """The observation noise of a shipped body's preset (``recipes/config/intersad_t/body/<body>.yaml``,
    Table I); None for a body without one (an MJCF file)."""
    if body not in registry.BODIES:
        return None
    return float(OmegaConf.load(BODY_PRESETS / f"{body}.yaml").env.obs_noise)


def aucs(body: str, defect: Defect, sequences: int, systems: int, anomaly_ratio: float, horizon: int,
         seed: int, obs_noise: float | None = None, detector: str = "iforest",
         feature: str = "response") -> list[float]:
    """ROC-AUC of RS-<detector> for sequences 0..sequences-1, each on its own test fleet."""
    noise = preset_obs_noise(body) if obs_noise is None else obs_noise
    out = []
    for k in range(sequences):
        fleet = registry.make_fleet(body, num_systems=systems, anomaly_ratio=anomaly_ratio, defect=defect,
                                    horizon=horizon, obs_noise=noise, seed=seed + k)
        policy = SharedRandomSequence(horizon, fleet.action_spec.shape[-1], seed=k)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # an unstable system is scored from its frozen state
            td = probe(fleet, policy)
        _, scores = score(td, Method(f"RS-{detector}", policy, registry.build("detector", detector), feature), seed + k)
        out.append(float(roc_auc_score(td[keys.LABEL][:, 0].numpy(), scores)))
    return out


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--defects", nargs="*", default=None,
                        help="names in a defect set or shipped thick defects (default: all of --set)")
    parser.add_argument("--set", default="unseen", choices=sorted(DEFECT_SETS), help="the defect set (default: unseen)")
    parser.add_argument("--body", default=None, help="with --defect: the body of the candidate")
    parser.add_argument("--defect", default=None, help="a candidate defect as JSON: a list of edits "
                        "{kind, field, names, value|add|scale} or {name, mass, edits}")
    parser.add_argument("--sequences", type=int, default=20, help="random sequences (and test fleets) per defect")
    parser.add_argument("--systems", type=int, default=1000)
    parser.add_argument("--anomaly-ratio", type=float, default=0.1)
    parser.add_argument("--horizon", type=int, default=10)
    parser.add_argument("--obs-noise", type=float, default=None, help="default: the body's preset noise")
    parser.add_argument("--detector", default="iforest", choices=["iforest", "lof", "ocsvm"],
                        help="default: iforest, the calibration's")
    parser.add_argument("--feature", default="response", choices=["response", "state", "trajectory"],
                        help="what the detector scores (test.feature; default: the recipe's, response)")
    parser.add_argument("--seed", type=int, default=1000, help="fleet k is seeded seed + k (the recipes' test seed)")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)  # as the recipes

    if args.defect is not None:
        if args.body is None:
            parser.error("--defect needs --body")
        defect = defect_from_config(json.loads(args.defect), name="candidate")
        todo = {defect.name: (args.body, defect)}
    else:
        known = {n: v for named in DEFECT_SETS.values() for n, v in named.items()} | {
            name: (body, DEFECTS[name]) for body, name in DEFAULT_DEFECT.items()}
        names = list(DEFECT_SETS[args.set]) if not args.defects else args.defects
        unknown = [n for n in names if n not in known]
        if unknown:
            parser.error(f"unknown defects {unknown}; known: {sorted(known)}")
        todo = {n: known[n] for n in names}

    results = {}
    print(f"{'defect':40s} {'body':8s} median   best  worst  ({args.sequences} sequences)")
    for name, (body, defect) in todo.items():
        start = time.perf_counter()
        a = aucs(body, defect, args.sequences, args.systems, args.anomaly_ratio, args.horizon, args.seed,
                 args.obs_noise, args.detector, args.feature)
        results[name] = dict(body=body, defect=repr(defect), median=round(float(np.median(a)), 4),
                             best=round(max(a), 4), worst=round(min(a), 4), roc_auc=[round(x, 4) for x in a],
                             seconds=round(time.perf_counter() - start, 1))
        r = results[name]
        print(f"{name:40s} {body:8s} {r['median']:.3f}  {r['best']:.3f}  {r['worst']:.3f}  ({r['seconds']} s)",
              flush=True)
    out = dict(detector=args.detector, feature=args.feature, sequences=args.sequences, systems=args.systems,
               anomaly_ratio=args.anomaly_ratio, horizon=args.horizon, seed=args.seed, defects=results)
    print(json.dumps(out))
    return out


if __name__ == "__main__":
    main()
