"""Throughput of a fleet's control steps: fast backend, reference backend, a raw ``mj_step`` loop.

All three step the same models (a fleet with the body's shipped defect) under the same random
actions, counted in system-control-steps per second (one system advanced by one control step,
i.e. frame-skip physics steps). Also times building a 1000-system fleet from a cold model cache.
The last output line is one JSON object.

    python benchmarks/fleet_step.py --body cheetah --systems 256 --steps 200 --rounds 5
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time

import mujoco
import torch

from components import registry
from intersad import keys
from intersad.fleet import compile_system


def fleet_rate(fleet, actions: torch.Tensor) -> float:
    """System-control-steps per second of ``fleet.step`` (resets excluded from the clock)."""
    td = fleet.reset()
    done, elapsed = 0, 0.0
    for a in actions:
        if td[keys.DONE].any():
            td = fleet.reset()
        td[keys.ACTION] = a
        start = time.perf_counter()
        td = fleet.step(td)["next"]
        elapsed += time.perf_counter() - start
        done += a.shape[0]
    return done / elapsed


def raw_rate(fleet, actions: torch.Tensor) -> float:
    """A plain Python loop of ``mujoco.mj_step`` over the fleet's models, frame-skip steps per action."""
    models = fleet.models
    datas = [mujoco.MjData(m) for m in models]
    for m, d, s in zip(models, datas, fleet.physics_state()):
        mujoco.mj_setState(m, d, s, mujoco.mjtState.mjSTATE_FULLPHYSICS)
    actions = actions.double().numpy()
    n = fleet.n_sub_steps
    start = time.perf_counter()
    for a in actions:
        for m, d, u in zip(models, datas, a):
            d.ctrl[:] = u
            mujoco.mj_step(m, d, n)
    return actions.shape[0] * actions.shape[1] / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--body", default="cheetah")
    parser.add_argument("--systems", type=int, default=256)
    parser.add_argument("--steps", type=int, default=200, help="control steps timed on the fast backend and raw loop")
    parser.add_argument("--reference-steps", type=int, default=20, help="control steps timed on the reference backend")
    parser.add_argument("--rounds", type=int, default=5, help="alternating rounds of the three timings")
    parser.add_argument("--control-timestep", type=float, default=None, help="seconds per action (default: the body's)")
    parser.add_argument("--nthread", type=int, default=None)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--torch-threads", type=int, default=1, help="as the recipes' torch_threads default")
    args = parser.parse_args()
    torch.set_num_threads(args.torch_threads)

    compile_system.cache_clear()
    start = time.perf_counter()
    registry.make_fleet(args.body, num_systems=1000, seed=args.seed, nthread=args.nthread)
    build_1000_s = time.perf_counter() - start

    common = dict(num_systems=args.systems, seed=args.seed, control_timestep=args.control_timestep)
    fast = registry.make_fleet(args.body, nthread=args.nthread, **common)
    g = torch.Generator().manual_seed(args.seed)
    low, high = fast.action_spec.space.low, fast.action_spec.space.high
    actions = low + (high - low) * torch.rand(args.steps, *low.shape, generator=g)

    reference = registry.make_fleet(args.body, backend="reference", **common)
    # Rounds alternate the three paths, so a load change on this shared machine hits them alike;
    # each figure is the median over rounds.
    rounds = {"fast": [], "reference": [], "raw": []}
    for _ in range(args.rounds):
        rounds["fast"].append(fleet_rate(fast, actions))
        rounds["reference"].append(fleet_rate(reference, actions[: args.reference_steps]))
        fast.reset()
        rounds["raw"].append(raw_rate(fast, actions))
    fast_rate, reference_rate, raw = (statistics.median(rounds[k]) for k in ("fast", "reference", "raw"))
    ratios = [f / r for f, r in zip(rounds["fast"], rounds["reference"])]

    print(f"fast {fast_rate:,.0f}  reference {reference_rate:,.0f}  raw {raw:,.0f} system-steps/s (medians of "
          f"{args.rounds} rounds); fast/reference {fast_rate / reference_rate:.1f}x (per round "
          f"{min(ratios):.1f}-{max(ratios):.1f}x), fast/raw {fast_rate / raw:.2f}x")
    print(json.dumps({
        "body": args.body,
        "systems": args.systems,
        "control_timestep": fast.control_timestep,
        "fast_steps_per_s": round(fast_rate, 1),
        "reference_steps_per_s": round(reference_rate, 1),
        "raw_mujoco_steps_per_s": round(raw, 1),
        "build_1000_s": round(build_1000_s, 4),
        "fast_over_reference": round(fast_rate / reference_rate, 2),
        "fast_over_raw": round(fast_rate / raw, 3),
        "rounds": {k: [round(v, 1) for v in vs] for k, vs in rounds.items()},
        "nthread": fast.simulator.batch.nthread,
        "load_avg_1m": os.getloadavg()[0],  # other processes on the machine slow the threaded fast path most
    }))


if __name__ == "__main__":
    main()
