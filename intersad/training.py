"""The InterSAD training loop, shared by InterSAD-T and InterSAD-R.

One iteration (paper, Algorithm 1): the collector probes a mini-batch of B systems for T steps with
the current policy; the trajectories go into the replay buffer (ERM); the encoder-decoder is updated
on B trajectories sampled from the buffer (or on the fresh batch without ERM); after the warm-up,
the policy is updated by SEN on the fresh batch. Which model loss runs (reconstruction for -T,
reward prediction for -R) is the caller's choice: this loop knows losses only by their outputs.

It must not read the ``system`` sub-tree (labels, indices): training is blind to which systems
are anomalous.
"""

from __future__ import annotations

import math
import shutil
from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from torchrl._utils import timeit
from torchrl.collectors import Collector
from tqdm import tqdm

from intersad import keys
from intersad.checkpoint import Checkpointer, replay_dump_dir
from intersad.tracking import rewind


@dataclass
class TrainSchedule:
    """How long and how fast one InterSAD model trains.

    Attributes:
        iterations: probing iterations (one mini-batch of B systems each).
        warmup: iterations of encoder-decoder training before SEN starts updating the policy.
        lr_model: Adam learning rate of the encoder-decoder.
        lr_policy: Adam learning rate of the policy.
        grad_clip: max gradient norm of both networks (the authors' code: 0.1).
        checkpoint_every: iterations between checkpoints (0: only at the end).
        log_every: iterations between logger writes.
        select_every: iterations between evaluations of ``train``'s ``select`` criterion after the
            warm-up (0: keep the last policy).
    """

    iterations: int = 4500
    warmup: int = 1000
    lr_model: float = 1e-3
    lr_policy: float = 1e-3
    grad_clip: float = 0.1
    checkpoint_every: int = 500
    log_every: int = 10
    select_every: int = 0

    def __post_init__(self):
        for name in ("iterations", "warmup", "checkpoint_every", "log_every", "select_every"):
            value = getattr(self, name)
            if not isinstance(value, int) or value < 0:
                raise ValueError(f"TrainSchedule.{name} must be a non-negative int, got {value!r}")
        for name in ("lr_model", "lr_policy", "grad_clip"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and value > 0 and math.isfinite(value)):
                raise ValueError(f"TrainSchedule.{name} must be a positive float, got {value!r}")


def _loss_sum(loss_td: TensorDictBase) -> torch.Tensor:
    return sum(v for k, v in loss_td.items() if k.startswith("loss_"))


def train(
    *,
    env,
    policy,
    model_loss,
    sen_loss=None,
    buffer=None,
    schedule: TrainSchedule,
    checkpointer: Checkpointer | None = None,
    logger=None,
    name: str = "InterSAD",
    progress: bool = True,
    on_first_batch=None,
    select=None,
) -> dict:
    """Train ``policy`` (by ``sen_loss``) and the encoder-decoder inside ``model_loss``.

    Args:
        env: the training fleet, a ``SystemsEnv`` whose batch is the B systems one probe visits.
        policy: ``TensorDictModule`` OBS -> ACTION, probed deterministically.
        model_loss: ``LossModule`` of the encoder-decoder (``ReconstructionLoss``/``RewardPredictionLoss``).
        sen_loss: ``SENLoss`` over the same policy, or ``None`` (the "w/o SEN" ablation).
        buffer: trajectory replay buffer, or ``None`` (the "w/o ERM" ablation: fresh batch only).
        checkpointer: resumes from its checkpoint if one exists, saves every ``checkpoint_every``.
        logger: a torchrl logger (``log_scalar``), or ``None``.
        name: metric prefix and progress-bar label.
        on_first_batch: called once with the first collected batch (labels excluded) before any
            update of a fresh run, e.g. ``encoder.fit_normalizer``; not called on a resume (what it
            set lives in the checkpoint).
        select: a label-free criterion ``policy -> float`` (lower is better), e.g.
            ``evaluation.response_spread`` on normal systems; every ``schedule.select_every``
            iterations after the warm-up it scores the policy, and the best-scoring policy is the
            one kept at the end (SEN can leave a saturated policy on a worse probe than it passed).

    Returns: the last iteration's metrics.
    """
    model_optim = torch.optim.Adam(model_loss.parameters(), lr=schedule.lr_model)
    policy_optim = torch.optim.Adam(policy.parameters(), lr=schedule.lr_policy)
    modules = {"policy": policy, "model_loss": model_loss}
    optimizers = {"model": model_optim, "policy": policy_optim}

    # A ring buffer that wraps overwrites slots a checkpoint still needs: it is saved with its data.
    wraps = buffer is not None and buffer.storage.max_size < schedule.iterations * env.batch_size.numel()
    on_disk = buffer is not None and getattr(buffer.storage, "scratch_dir", None) is not None
    if checkpointer is not None and on_disk and (wraps or not checkpointer.exists()):
        # a storage no checkpoint reads in place (a fresh start's, or one refilled from the checkpoint's
        # copy) is a killed run's leftover: it goes, as torchrl will not write over it
        shutil.rmtree(replay_dump_dir(buffer), ignore_errors=True)
    start, best = 0, {"score": float("inf"), "policy": None, "iteration": None}
    if checkpointer is not None and checkpointer.exists():
        state = checkpointer.restore(modules=modules, optimizers=optimizers, env=env, buffer=buffer)
        start, best = state["iteration"], state.get("extra", {}).get("selection", best)
    rewind(logger, name, start)  # what a killed run logged after its checkpoint is logged again
    remaining = schedule.iterations - start
    metrics: dict = {}
    if remaining <= 0:
        return metrics

    frames = env.batch_size.numel() * env.horizon
    # The collector steps the very policy object SEN updates (same process, same device), so no
    # weight synchronisation is needed between iterations.
    collector = Collector(env, policy, frames_per_batch=frames, total_frames=frames * remaining, trust_policy=True)
    if start:  # building the collector ran the policy once (exploration noise and all): back to the checkpoint's RNG
        torch.set_rng_state(state["torch_rng"])

    def update(loss_module, optimizer, params, data):
        optimizer.zero_grad(set_to_none=True)
        loss_td = loss_module(data)
        _loss_sum(loss_td).backward()
        torch.nn.utils.clip_grad_norm_(params, schedule.grad_clip)
        optimizer.step()
        return loss_td.detach()

    model_params = list(model_loss.parameters())
    policy_params = list(policy.parameters())
    bar = tqdm(total=schedule.iterations, initial=start, desc=name, disable=not progress, dynamic_ncols=True)
    try:
        for iteration, batch in enumerate(collector, start=start + 1):
            batch = batch.exclude(keys.SYSTEM)  # labels stay out of every loss and the buffer
            if iteration == 1 and on_first_batch is not None:
                on_first_batch(batch)
            with timeit("train/model"):
                if buffer is not None:
                    buffer.extend(batch)
                    model_batch = buffer.sample()
                else:
                    model_batch = batch
                model_td = update(model_loss, model_optim, model_params, model_batch)
            sen_td, sen_active = None, sen_loss is not None and iteration > schedule.warmup
            if sen_active:
                with timeit("train/sen"):
                    sen_td = update(sen_loss, policy_optim, policy_params, batch)
            elif sen_loss is not None:  # warm-up: no update, but the bar still shows the embedding spread
                with torch.no_grad():
                    sen_td = sen_loss(batch)

            metrics = {f"{name}/{k}": v.item() for k, v in model_td.items() if v.numel() == 1}
            if sen_td is not None:
                metrics.update({f"{name}/{k}": v.item() for k, v in sen_td.items() if v.numel() == 1})
            metrics[f"{name}/task_reward"] = batch["next", keys.REWARD].mean().item()
            if select is not None and sen_active and schedule.select_every and iteration % schedule.select_every == 0:
                score = float(select(policy))
                metrics[f"{name}/select"] = score
                if score < best["score"]:
                    best = {"score": score, "iteration": iteration,
                            "policy": {k: v.clone() for k, v in policy.state_dict().items()}}
            bar.update(1)
            bar.set_postfix({k.rsplit("/", 1)[1]: f"{v:.4g}" for k, v in metrics.items()}, refresh=False)
            if logger is not None and iteration % schedule.log_every == 0:
                for key, value in metrics.items():
                    logger.log_scalar(key, value, step=iteration)
            last = iteration == schedule.iterations
            if last and best["policy"] is not None:
                policy.load_state_dict(best["policy"])
                metrics[f"{name}/selected_iteration"] = best["iteration"]
            if checkpointer is not None and (
                last or (schedule.checkpoint_every and iteration % schedule.checkpoint_every == 0)
            ):
                checkpointer.save(
                    iteration=iteration, modules=modules, optimizers=optimizers, env=env, buffer=buffer, done=last,
                    extra={"selection": best}, replay_data=wraps,
                )
    finally:
        bar.close()
        collector.shutdown()
    return metrics
