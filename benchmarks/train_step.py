"""Training speed of InterSAD-T's paper loop: one seed alone against populations of K seeds.

Each K trains the recipe's paper loop (SEN + ERM, the body preset's fleet, network sizes, noise and
policy selection; no checkpoints) on K training seeds: K = 1 through ``training.train``, K > 1 as
one population (``training.train_population``). Iterations are timed in both phases of a
training, the warm-up (encoder-decoder only) and SEN, a few untimed ones first; the full training
(``train.iterations``, of which ``train.warmup`` warm-up) is extrapolated from the two per-iteration
times. ``iterations_per_s`` counts member iterations: K per loop iteration. The last line is JSON.

Each K also gets a compute floor (``floor_training_s``): the same full training's arithmetic with
nothing around it: ``mujoco.batch.Batch.step`` on K x B of the body's systems, T steps a probe, and
the networks' products in bare torch at the recipe's sizes (the policy's forward at every step;
the encoder-decoder's reconstruction update; SEN's update; the warm-up's logged SEN forward), no
TensorDict, env, collector, replay or loss module. A population's networks are timed as one
stacked batch (``torch.baddbmm``, the LSTM unrolled), one seed's as torch's own layers. What the
loop takes above its floor is the framework's overhead; the floor itself bounds what cutting
overhead can reach.

    python benchmarks/train_step.py --body cheetah --k 1 4 8
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time
from pathlib import Path

import mujoco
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
    """A logger that only notes when each logged iteration logged: the loop's own clock (every
    ``train.log_every`` iterations, so the loop runs as the recipe runs it)."""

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


def floor(cfg, k: int, iterations: int = 200) -> dict:
    """Per-iteration milliseconds of the bare arithmetic of the warm-up and SEN phases (module docstring)."""
    B, T, H, D = cfg.train.batch_size, cfg.env.horizon, cfg.model.hidden, cfg.model.embed_dim
    fleet = registry.make_fleet(cfg.env, num_systems=k * cfg.train.num_systems, anomaly_ratio=0.0, seed=0,
                                num_probe=k * B)
    S, A = fleet.observation_spec[OBS].shape[-1], fleet.action_spec.shape[-1]
    batch, frame_skip = fleet.simulator.batch, fleet.simulator.frame_skip
    fleet.reset()  # every slot holds one of the fleet's systems, at its initial state
    batch.bind("ctrl")[:] = 0.5
    g = torch.Generator().manual_seed(0)

    def weight(*shape):
        return (0.1 * torch.randn(k, *shape, generator=g)).requires_grad_()

    def linear(x, w, b):  # x [k, rows, in]
        return torch.nn.functional.linear(x[0], w[0], b[0])[None] if k == 1 else torch.baddbmm(
            b.unsqueeze(1), x, w.transpose(1, 2))

    sizes = [S, *cfg.policy.hidden, A]
    policy_w = [p for i, o in zip(sizes, sizes[1:]) for p in (weight(o, i), weight(o))]

    def policy(x):
        for j in range(0, len(policy_w), 2):
            x = linear(x, *policy_w[j:j + 2])
            x = torch.relu(x) if j + 2 < len(policy_w) else torch.tanh(x)
        return x

    def lstm_seq(i, o):  # Linear -> LSTM(H) -> Linear, as components.encoders.LSTMSeq
        w = [weight(H, i), weight(H), weight(4 * H, H), weight(4 * H, H), weight(4 * H), weight(o, H), weight(o)]
        fused = torch.nn.LSTM(H, H, batch_first=True)

        def run(x):  # [k, B, T, i]
            x = linear(x.flatten(1, 2), w[0], w[1])
            if k == 1:
                h = fused(x.view(B, T, H))[0].reshape(1, B * T, H)
            else:  # the unrolled recurrence of a population (components.encoders.LSTMSeq._unrolled)
                gx, hs, h, c = linear(x, w[2], w[4]).view(k, B, T, 4 * H), [], None, None
                for t in range(T):
                    z = gx[:, :, t] if h is None else gx[:, :, t] + torch.bmm(h, w[3].transpose(1, 2))
                    s, u = torch.sigmoid(z), torch.tanh(z[..., 2 * H:3 * H])
                    c = s[..., :H] * u if c is None else torch.addcmul(s[..., H:2 * H] * c, s[..., :H], u)
                    h = s[..., 3 * H:] * torch.tanh(c)
                    hs.append(h)
                h = torch.stack(hs, 2).flatten(1, 2)
            return linear(h, w[5], w[6]).view(k, B, T, o)
        return run, w + (list(fused.parameters()) if k == 1 else [])

    (encoder, enc_w), (decoder, dec_w) = lstm_seq(S + A, D), lstm_seq(D, S + A)
    model_optim = torch.optim.Adam(enc_w + dec_w, fused=True)
    policy_optim = torch.optim.Adam(policy_w, fused=True)
    obs, trajectory = torch.randn(k, B, T, S, generator=g), torch.randn(k, B, T, S + A, generator=g)

    def step(optimizer, loss):
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        params = [p for group in optimizer.param_groups for p in group["params"]]
        torch.nn.utils.clip_grad_norm_(params, cfg.train.grad_clip)
        optimizer.step()

    def embedding():
        actions = policy(obs.flatten(1, 2)).view(k, B, T, A)
        return encoder(torch.cat([obs, actions], -1)).flatten(2)

    def collect():
        for _ in range(T):
            batch.step(None, nstep=frame_skip, stage=mujoco.mjtStage.mjSTAGE_VEL)
            with torch.no_grad():
                policy(obs[:, :, 0])

    phases = {
        "collect": collect,
        "model": lambda: step(model_optim, (decoder(encoder(trajectory)) - trajectory).square().mean((1, 2, 3)).sum()),
        "sen": lambda: step(policy_optim, -embedding().var(1).sum()),
        "sen_forward": lambda: torch.no_grad()(embedding)(),
    }
    ms = {}
    for name, run in phases.items():
        for _ in range(10):
            run()
        start = time.perf_counter()
        for _ in range(iterations):
            run()
        ms[name] = 1000 * (time.perf_counter() - start) / iterations
    # the warm-up runs SEN's forward on its logged iterations only (training.TrainSchedule.log_every)
    warm = ms["collect"] + ms["model"] + ms["sen_forward"] / cfg.train.log_every
    sen = ms["collect"] + ms["model"] + ms["sen"]
    return {"floor_training_s": _full_training(cfg, warm, sen) / 1000, "floor_ms": ms}


def measure(cfg, k: int, warmup_its: int, sen_its: int, skip: int, update_threads: int | None) -> dict:
    clock = IterationClock()
    schedule = TrainSchedule(iterations=warmup_its + sen_its, warmup=warmup_its, lr_model=cfg.train.lr_model,
                             lr_policy=cfg.train.lr_policy, grad_clip=cfg.train.grad_clip, checkpoint_every=0,
                             log_every=cfg.train.log_every, select_every=cfg.train.select_every)
    train_population(members(cfg, k), schedule=schedule, logger=clock, progress=False, update_threads=update_threads)
    t = clock.times

    def per_iteration(first, last):  # seconds per loop iteration over iterations first+1 .. last
        return (t[last] - t[first]) / (last - first)

    warm = per_iteration(skip, warmup_its)
    sen = per_iteration(warmup_its + skip, warmup_its + sen_its)
    full = _full_training(cfg, warm, sen)
    return {"iterations_per_s": k * cfg.train.iterations / full, "full_training_s": full,
            "warmup_iteration_ms": 1000 * warm, "sen_iteration_ms": 1000 * sen,
            "timed_iterations": {"warmup": warmup_its - skip, "sen": sen_its - skip}}


def _full_training(cfg, warm: float, sen: float) -> float:
    """A full training's time from a warm-up and a SEN iteration's (``train.warmup`` of ``train.iterations``)."""
    return cfg.train.warmup * warm + (cfg.train.iterations - cfg.train.warmup) * sen


def _median(rounds: list[dict], key: str) -> dict:
    """The round whose ``key`` is the median (the lower middle one of an even count)."""
    middle = statistics.median_low(x[key] for x in rounds)
    return next(x for x in rounds if x[key] == middle)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--body", default="cheetah")
    parser.add_argument("--k", type=int, nargs="+", default=[1, 4, 8], help="population sizes to time")
    parser.add_argument("--warmup-iterations", type=int, default=60, help="warm-up phase iterations run")
    parser.add_argument("--sen-iterations", type=int, default=210, help="SEN phase iterations run")
    parser.add_argument("--skip", type=int, default=10, help="untimed iterations at the start of each phase")
    parser.add_argument("--rounds", type=int, default=3, help="rounds over every K, alternating; the median is kept")
    parser.add_argument("--floor-iterations", type=int, default=200, help="timed repeats of each floor phase")
    parser.add_argument("--update-threads", type=int, default=None,
                        help="torch threads of a population's updates (default: torch_threads; 0: every core)")
    args = parser.parse_args()
    if min(args.warmup_iterations, args.sen_iterations) <= args.skip:
        parser.error("--warmup-iterations and --sen-iterations must exceed --skip")
    with initialize_config_dir(config_dir=str(CONFIG), version_base=None):
        cfg = compose("config", overrides=[f"body={args.body}"])
    every = cfg.train.log_every
    for name in ("warmup_iterations", "sen_iterations", "skip"):
        if getattr(args, name) % every:
            flag = f"--{name.replace('_', '-')}={getattr(args, name)}"
            parser.error(f"{flag} must be a multiple of train.log_every={every} (the clock reads logged iterations)")
    torch.set_num_threads(cfg.torch_threads)
    load = os.getloadavg()[0]
    rounds, floors = {k: [] for k in args.k}, {k: [] for k in args.k}
    for i in range(args.rounds):  # alternating, so a noisy minute on a shared machine hits every K alike
        for k in args.k:
            r = measure(cfg, k, args.warmup_iterations, args.sen_iterations, args.skip, args.update_threads)
            rounds[k].append(r)
            floors[k].append(floor(cfg, k, args.floor_iterations))
            print(f"round {i + 1}: K={k} {r['full_training_s']:.0f} s, floor {floors[k][-1]['floor_training_s']:.0f} s",
                  flush=True)
    results = {}
    for k in args.k:
        r = results[str(k)] = {**_median(rounds[k], "full_training_s"), **_median(floors[k], "floor_training_s")}
        print(f"K={k}: {r['full_training_s']:.0f} s for a full {cfg.train.iterations}-iteration training "
              f"(extrapolated; warm-up {r['warmup_iteration_ms']:.1f} ms/it, SEN {r['sen_iteration_ms']:.1f} ms/it), "
              f"{r['iterations_per_s']:.1f} member iterations/s; compute floor {r['floor_training_s']:.0f} s "
              f"(the loop takes {r['full_training_s'] / r['floor_training_s']:.2f}x it)", flush=True)
    if "1" in results:
        for k, r in results.items():
            print(f"K={k}: {r['full_training_s'] / results['1']['full_training_s']:.2f}x the wall time of K=1 "
                  f"(floors: {r['floor_training_s'] / results['1']['floor_training_s']:.2f}x)")
    print(json.dumps({"body": args.body, "k": results, "rounds": args.rounds, "load_before": load,
                      "extrapolated": True, "cpus": len(os.sched_getaffinity(0))}))


if __name__ == "__main__":
    main()
