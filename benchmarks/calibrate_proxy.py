"""How visible each kind of the sensitivity proxy's random defects is to random probing, per body.

    python benchmarks/calibrate_proxy.py --body cheetah                  # widths 0.5, 1, 2, 4 of today's ranges
    python benchmarks/calibrate_proxy.py --body ant --widths 1 2 --sequences 4
    python benchmarks/calibrate_proxy.py --body walker --kinds gear damping --widths 4 8    # some kinds only
    python benchmarks/calibrate_proxy.py --body path/to/robot.xml --obs-noise 0.02 --control-timestep 0.02

For each perturbation kind (radius, density, gear, damping) and width w: a proxy of that kind alone
(``intersad.sensitivity.SensitivityProxy``, the recipe's sizes: 450 nominal bodies, two random defects
of 50; the body preset's observation noise; seed ``--seed``) whose range is the default
``PerturbationRanges`` range widened on a log scale, ``(low ** w, high ** w)``; it scores
``--sequences`` shared random sequences (``SharedRandomSequence(T, action_dim, seed=1000 + k)``, the
proxy's iForest on the response). Prints one line per kind and width (median and best ROC-AUC), then
per kind the width at which the median reaches ``--target`` (interpolated between the two widths that
bracket it, on a log scale) and the range it gives, as ``proxy.<kind>=[low,high]`` overrides for
``recipes/intersad_t.py`` and as a ``proxy:`` block for a body preset (the shipped bodies' presets in
``recipes/config/intersad_t/body/`` hold theirs). A kind that no width brackets is named with what each
width gave, and the command line of the widths to try next (wider where every median fell short,
narrower where every one passed). The last line is a JSON object with every score.

A kind whose median sits near .5 adds noise to the proxy's mean, one near 1 adds nothing that tells
probes apart: calibrated to a median of ~.7, as the unseen defects were (``calibrate_defects.py``),
every kind informs the search. Label-free: only the nominal body and its own random defects are read.
"""

from __future__ import annotations

import argparse
import json
import math
import shlex
import sys
import warnings
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.calibrate_defects import preset_obs_noise  # noqa: E402
from components import registry  # noqa: E402
from intersad.body_contract import Body  # noqa: E402
from intersad.probes import SharedRandomSequence  # noqa: E402
from intersad.sensitivity import KINDS, NoElement, PerturbationRanges, SensitivityProxy  # noqa: E402


def widened(kind: str, width: float) -> tuple[float, float]:
    """The default range of ``kind`` widened by ``width`` on a log scale."""
    low, high = getattr(PerturbationRanges(), kind)
    return round(low ** width, 3), round(high ** width, 3)


def medians(body: Body, kind: str, widths, sequences: int, seed: int, horizon: int = 10, **proxy_kwargs
            ) -> dict[float, list[float]]:
    """``{width: [ROC-AUC of each random sequence]}`` on a proxy of ``kind`` alone (``proxy_kwargs``:
    its sizes and the protocol's ``obs_noise``, ``control_timestep``...)."""
    out = {}
    for w in widths:
        ranges = PerturbationRanges(**{k: (widened(kind, w) if k == kind else None) for k in KINDS})
        proxy = SensitivityProxy(body, ranges=ranges, detectors=registry.named_detectors(["iforest"]),
                                 feature="response", seed=seed, horizon=horizon, **proxy_kwargs)
        action_dim = proxy.fleet.action_spec.shape[-1]
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # an unstable system is scored from its frozen state
            out[w] = [float(proxy(SharedRandomSequence(horizon, action_dim, seed=1000 + k))) for k in range(sequences)]
    return out


def width_at(target: float, med: dict[float, float]) -> float | None:
    """The width whose median reaches ``target``, interpolated on a log scale; None if none brackets it."""
    ws = sorted(med)
    for a, b in zip(ws, ws[1:]):
        if min(med[a], med[b]) <= target <= max(med[a], med[b]) and med[a] != med[b]:
            t = (target - med[a]) / (med[b] - med[a])
            return round(math.exp(math.log(a) + t * (math.log(b) - math.log(a))), 2)
    return None


def next_widths(target: float, med: dict[float, float]) -> tuple[str, list[float]]:
    """The widths to try when none tried brackets ``target``: past the widest (every median below it:
    ``("wider", [the widest, 2x, 4x])``) or short of the narrowest (every median above: ``("narrower",
    [1/4, 1/2 of the narrowest, the narrowest])``), the edge kept so that the next run brackets it."""
    ws = sorted(med)
    if all(m < target for m in med.values()):
        return "wider", [ws[-1], ws[-1] * 2, ws[-1] * 4]
    if all(m > target for m in med.values()):
        return "narrower", [ws[0] / 4, ws[0] / 2, ws[0]]
    return "between", sorted({*ws, *(math.sqrt(a * b) for a, b in zip(ws, ws[1:]))})  # flat at the target


def command(parser: argparse.ArgumentParser, args: argparse.Namespace, **changes) -> str:
    """The command line of this script with ``args`` (the options left at their defaults left out) and ``changes``."""
    words = ["python", "benchmarks/calibrate_proxy.py"]
    for action in parser._actions:
        if not action.option_strings or action.dest == "help":
            continue
        value = changes.get(action.dest, getattr(args, action.dest))
        if action.dest != "body" and value == action.default:
            continue
        words += [action.option_strings[0], *(f"{v:g}" if isinstance(v, float) else str(v)
                                              for v in (value if isinstance(value, list) else [value]))]
    return shlex.join(words)


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--body", required=True,
                        help=f"a shipped body ({', '.join(registry.BODIES)}) or an MJCF file")
    parser.add_argument("--obs-noise", type=float, default=None,
                        help="the test fleets' observation noise (default: the body preset's; needed for a file)")
    parser.add_argument("--control-timestep", type=float, default=None,
                        help="seconds per action (default: the body's own, as the recipe's env.control_timestep=null)")
    parser.add_argument("--widths", type=float, nargs="+", default=[0.5, 1, 2, 4])
    parser.add_argument("--kinds", nargs="+", choices=KINDS, default=list(KINDS), help="the kinds to calibrate")
    parser.add_argument("--sequences", type=int, default=10)
    parser.add_argument("--target", type=float, default=0.7, help="the median ROC-AUC a calibrated kind reaches")
    parser.add_argument("--seed", type=int, default=4242, help="the proxy's seed (apart from every recipe's)")
    parser.add_argument("--num-normal", type=int, default=450, help="the proxy's nominal bodies (the recipe's)")
    parser.add_argument("--per-group", type=int, default=50, help="bodies carrying each random defect (the recipe's)")
    args = parser.parse_args(argv)
    try:
        body = registry.body(args.body)  # built once: every kind and width probes the same body
    except (ValueError, FileNotFoundError) as e:
        parser.error(f"--body {args.body}: {e}")
    noise = preset_obs_noise(args.body) if args.obs_noise is None else args.obs_noise
    if noise is None:
        parser.error(f"--obs-noise is needed for --body {args.body} (the noise its test fleets will have)")
    proxy_kwargs = {"obs_noise": noise, "control_timestep": args.control_timestep, "num_normal": args.num_normal,
             "per_group": args.per_group}
    torch.set_num_threads(1)  # as the recipes

    results, overrides = {}, []
    for kind in args.kinds:
        try:
            scores = medians(body, kind, args.widths, args.sequences, args.seed, **proxy_kwargs)
        except NoElement:
            print(f"{kind:8s} the body has no element of this kind: the proxy leaves it out")
            continue
        med = {w: float(np.median(v)) for w, v in scores.items()}
        for w, v in scores.items():
            print(f"{kind:8s} width {w:<5g} range {list(widened(kind, w))}  median {med[w]:.3f}  best {max(v):.3f}")
        w = width_at(args.target, med)
        results[kind] = {"widths": {str(k): [round(x, 4) for x in v] for k, v in scores.items()}, "width_at_target": w,
                         "range_at_target": None if w is None else list(widened(kind, w))}
        if w is not None:
            overrides.append(f"proxy.{kind}=[{','.join(map(str, widened(kind, w)))}]")
        else:
            direction, widths = next_widths(args.target, med)
            results[kind]["medians"] = {str(k): round(m, 4) for k, m in med.items()}
            results[kind]["next"] = {"direction": direction, "widths": widths,
                                     "command": command(parser, args, kinds=[kind], widths=widths)}
    retry = {}  # widths to try next -> the kinds that need them
    for kind, r in results.items():
        if r["width_at_target"] is not None:
            print(f"{kind:8s} median {args.target} at width {r['width_at_target']}: range {r['range_at_target']}")
            continue
        tried = ", ".join(f"{float(w):g} -> {m:.3f}" for w, m in r["medians"].items())
        where = {"wider": f"every median is below {args.target}: try wider widths",
                 "narrower": f"every median is above {args.target}: try narrower widths",
                 "between": "the medians sit at it: try widths between"}[r["next"]["direction"]]
        widths = r["next"]["widths"]
        print(f"{kind:8s} median {args.target}: no width brackets it (width -> median: {tried}); {where} "
              f"{' '.join(f'{w:g}' for w in widths)}")
        retry.setdefault(tuple(widths), []).append(kind)
    for widths, kinds in retry.items():
        print(f"next, for {' and '.join(kinds)}: {command(parser, args, kinds=kinds, widths=list(widths))}")
    print("overrides:", " ".join(overrides) if overrides else "(none: no kind's width brackets the target)")
    block = [f"  {kind}: {r['range_at_target']}\n" for kind, r in results.items() if r["range_at_target"] is not None]
    print("as a body preset's block:\nproxy:\n" + "".join(block), end="")
    out = {"body": args.body, "target": args.target, "sequences": args.sequences, "kinds": results}
    print(json.dumps(out))
    return out


if __name__ == "__main__":
    main()
