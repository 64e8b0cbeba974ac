"""Training speed of InterSAD-T's paper loop: one seed alone against populations of K seeds.

Each K trains the recipe's paper loop (SEN + ERM, the body preset's fleet, network sizes, noise and
policy selection; no checkpoints) on K training seeds: K = 1 through ``training.train``, K > 1 as
one population (``training.train_population``). Iterations are timed in both phases of a
training, the warm-up (encoder-decoder only) and SEN, a few untimed ones first; the full training
(``train.iterations``, of which ``train.warmup`` warm-up) is extrapolated from the two per-iteration
times. ``iterations_per_s`` counts member iterations: K per loop iteration. The last line is JSON.

    python benchmarks/train_step.py --body cheetah --k 1 4 8
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time
from pathlib import Path

import torch
from hydra import compose, initialize_config_dir

from components import registry
from components.registry import build
from intersad.evaluation import response_spread
from intersad.keys import OBS
from intersad.losses import ReconstructionLoss, SENLoss
from intersad.replay import make_trajectory_buffer
from intersad.training import Member, TrainSchedule, train_population

CONFIG = Path(__file__).resolve().parents[1] / "recipes" / "config" / "intersad_t"


class IterationClock:
    """A logger that only notes when each iteration logged (``log_every=1``): the loop's own clock."""

    def __init__(self):
        self.times: dict[int, float] = {}

    def log_scalar(self, name, value, step):
        self.times.setdefault(step, time.perf_counter())


def members(cfg, k: int) -> list[Member]:
    """The recipe's paper-loop members for seeds 0 .. k-1 (buffers in RAM)."""
    out = []
    for seed in range(k):
        env_kw = dict(num_systems=cfg.train.num_systems, anomaly_ratio=0.0, seed=seed)
        env = registry.make_fleet(cfg.env, **env_kw, num_probe=cfg.train.batch_size)
        select_fleet = registry.make_fleet(cfg.env, **env_kw)
        obs_dim, action_dim = env.observation_spec[OBS].shape[-1], env.action_spec.shape[-1]
        torch.manual_seed(seed)
        pi = build("policy", cfg.policy, obs_dim=obs_dim, action_dim=action_dim)
        size = dict(obs_dim=obs_dim, action_dim=action_dim, hidden=cfg.model.hidden, embed_dim=cfg.model.embed_dim,
                    horizon=cfg.env.horizon)
        enc, dec = build("encoder", cfg.model.encoder, **size), build("decoder", cfg.model.decoder, **size)
        out.append(Member(
            env=env, policy=pi, model_loss=ReconstructionLoss(enc, dec), sen_loss=SENLoss(pi, enc, form=cfg.sen.form),
            buffer=make_trajectory_buffer(cfg.replay.capacity, batch_size=cfg.train.batch_size, seed=seed),
            name=f"seed{seed}", on_first_batch=enc.fit_normalizer,
            select=lambda p, enc=enc, fleet=select_fleet: response_spread(fleet, p, scale=enc.normalizer.scale)))
    return out


def measure(cfg, k: int, warmup_its: int, sen_its: int, skip: int, update_threads: int | None) -> dict:
    clock = IterationClock()
    schedule = TrainSchedule(iterations=warmup_its + sen_its, warmup=warmup_its, lr_model=cfg.train.lr_model,
                             lr_policy=cfg.train.lr_policy, grad_clip=cfg.train.grad_clip, checkpoint_every=0,
                             log_every=1, select_every=cfg.train.select_every)
    train_population(members(cfg, k), schedule=schedule, logger=clock, progress=False, update_threads=update_threads)
    t = clock.times

    def per_iteration(first, last):  # seconds per loop iteration over iterations first+1 .. last
        return (t[last] - t[first]) / (last - first)

    warm = per_iteration(skip, warmup_its)
    sen = per_iteration(warmup_its + skip, warmup_its + sen_its)
    full = cfg.train.warmup * warm + (cfg.train.iterations - cfg.train.warmup) * sen
    return {"iterations_per_s": k * cfg.train.iterations / full, "full_training_s": full,
            "warmup_iteration_ms": 1000 * warm, "sen_iteration_ms": 1000 * sen,
            "timed_iterations": {"warmup": warmup_its - skip, "sen": sen_its - skip}}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--body", default="cheetah")
    parser.add_argument("--k", type=int, nargs="+", default=[1, 4, 8], help="population sizes to time")
    parser.add_argument("--warmup-iterations", type=int, default=60, help="warm-up phase iterations run")
    parser.add_argument("--sen-iterations", type=int, default=210, help="SEN phase iterations run")
    parser.add_argument("--skip", type=int, default=10, help="untimed iterations at the start of each phase")
    parser.add_argument("--rounds", type=int, default=3, help="rounds over every K, alternating; the median is kept")
    parser.add_argument("--update-threads", type=int, default=None,
                        help="torch threads of a population's updates (default: torch_threads; 0: every core)")
    args = parser.parse_args()
    if min(args.warmup_iterations, args.sen_iterations) <= args.skip:
        parser.error("--warmup-iterations and --sen-iterations must exceed --skip")
    with initialize_config_dir(config_dir=str(CONFIG), version_base=None):
        cfg = compose("config", overrides=[f"body={args.body}"])
    torch.set_num_threads(cfg.torch_threads)
    load = os.getloadavg()[0]
    rounds = {k: [] for k in args.k}
    for i in range(args.rounds):  # alternating, so a noisy minute on a shared machine hits every K alike
        for k in args.k:
            rounds[k].append(measure(cfg, k, args.warmup_iterations, args.sen_iterations, args.skip,
                                     args.update_threads))
            print(f"round {i + 1}: K={k} {rounds[k][-1]['full_training_s']:.0f} s", flush=True)
    results = {}
    for k in args.k:
        middle = statistics.median_low(x["full_training_s"] for x in rounds[k])
        r = results[str(k)] = next(x for x in rounds[k] if x["full_training_s"] == middle)
        print(f"K={k}: {r['full_training_s']:.0f} s for a full {cfg.train.iterations}-iteration training "
              f"(extrapolated; warm-up {r['warmup_iteration_ms']:.1f} ms/it, SEN {r['sen_iteration_ms']:.1f} ms/it), "
              f"{r['iterations_per_s']:.1f} member iterations/s", flush=True)
    if "1" in results:
        for k, r in results.items():
            print(f"K={k}: {r['full_training_s'] / results['1']['full_training_s']:.2f}x the wall time of K=1")
    print(json.dumps({"body": args.body, "k": results, "rounds": args.rounds, "load_before": load,
                      "extrapolated": True, "cpus": len(os.sched_getaffinity(0))}))


if __name__ == "__main__":
    main()
