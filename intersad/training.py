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

import os
import shutil
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Callable

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl import timeit
from torchrl.collectors import Collector
from torchrl.data import TensorDictReplayBuffer
from torchrl.envs import EnvBase
from torchrl.objectives import LossModule
from tqdm import tqdm

from intersad import keys
from intersad.checkpoint import Checkpointer, atomic_save, replay_dump_dir
from intersad.config import ConfigError, integer, number, shown
from intersad.population import PopulationFleet
from intersad.stacking import SingleModules, StackedModules, StackedPolicy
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
        log_every: iterations between logger writes (0: none). The warm-up computes SEN's metrics
            (the embedding spread) only on those iterations, as it updates nothing by them.
        select_every: iterations between evaluations of ``train``'s ``select`` criterion after the
            warm-up (0: keep the last policy).
        snapshot_every: iterations between snapshots of a member's policy and encoder-decoder
            (``snapshots/<iteration>.pt`` beside its checkpoint, iteration 0 included; 0: none), for
            learning curves (``recipes/figures.py``); they change nothing of the training.
    """

    iterations: int = 4500
    warmup: int = 1000
    lr_model: float = 1e-3
    lr_policy: float = 1e-3
    grad_clip: float = 0.1
    checkpoint_every: int = 500
    log_every: int = 10
    select_every: int = 0
    snapshot_every: int = 0

    def __post_init__(self):
        # the recipes' config rules of these train.* keys (intersad.config.schedule_check): messages
        # name the key as typed on the command line
        rules = {**{name: integer(min=0) for name in ("iterations", "warmup", "checkpoint_every", "log_every",
                                                     "select_every", "snapshot_every")},
                 **{name: number(min=0, open_min=True) for name in ("lr_model", "lr_policy", "grad_clip")}}
        for name, rule in rules.items():
            problem = rule(getattr(self, name))
            if problem:
                raise ConfigError(f"train.{name}={shown(getattr(self, name))}: {problem}")


def _loss_sum(loss_td: TensorDictBase) -> torch.Tensor:
    # a population's losses are [K]: their sum's gradient is each member's own on its own parameters
    return sum(v.sum() for k, v in loss_td.items() if k.startswith("loss_"))


@dataclass
class Member:
    """What one trained model brings to the loop: ``train``'s arguments of that name, for one seed."""

    env: EnvBase
    policy: TensorDictModuleBase
    model_loss: LossModule
    sen_loss: LossModule | None = None
    buffer: TensorDictReplayBuffer | None = None
    checkpointer: Checkpointer | None = None
    name: str = "InterSAD"
    on_first_batch: Callable | None = None
    select: Callable | dict | None = None
    selected: dict | None = None

    @property
    def modules(self) -> dict:
        return {"policy": self.policy, "model_loss": self.model_loss}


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
    selected=None,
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
            Several: ``{name: criterion}``, each keeping its own best; the first's is kept in
            ``policy``, each other's loaded into ``selected[name]`` (a module of the policy's
            architecture) at the end. The criteria choose among the snapshots of one training: they
            change nothing of it.
        selected: ``{name: module}`` for the criteria of ``select`` after its first.

    Returns: the last iteration's metrics.
    """
    member = Member(env, policy, model_loss, sen_loss, buffer, checkpointer, name, on_first_batch, select, selected)
    return train_population([member], schedule=schedule, logger=logger, progress=progress)[0]


class _MemberOptimizer:
    """Member k's view of a (possibly stacked) optimizer, for its checkpoint."""

    def __init__(self, nets, optimizer, k):
        self.nets, self.optimizer, self.k = nets, optimizer, k

    def state_dict(self):
        return self.nets.optimizer_state(self.optimizer, self.k)


def train_population(
    members: list[Member],
    *,
    schedule: TrainSchedule,
    checkpointer: Checkpointer | None = None,
    logger=None,
    progress: bool = True,
    nthread: int | None = None,
    update_threads: int | None = None,
) -> list[dict]:
    """Train K members in one loop, as one batch: ``train`` for each, at once (``intersad.population``).

    Member k sees exactly what it sees trained alone with ``train``: its own fleet (its systems,
    initial states and noise), replay buffer (seed it: ``make_trajectory_buffer(seed=...)``),
    optimiser state, warm-up, selection and checkpoints. One member is trained by ``train``'s own
    path (its modules called directly). With K > 1 the members' fleets must be fast-backend
    ``FleetEnv``s (they are joined into one ``PopulationFleet``), their networks of one
    architecture (stacked, ``StackedModules``), and their policies deterministic: exploration
    noise drawn from torch's global generator would be shared between members.

    Args:
        members: one ``Member`` per trained model, all with or all without SEN and replay.
        checkpointer: with K > 1, where the population's checkpoint goes (every member's state in
            one file, written atomically); needed when the members have checkpointers. A member's
            own checkpoint is written at the end, the same file ``train`` writes.
        nthread: threads of the population's physics batch (default: the first fleet's).
        update_threads: torch's intra-op threads during a population's network updates (default:
            torch's own setting; 0: every core this process may use). The K-fold batched products
            gain from a second thread where one member's small ones do not (cheetah, K = 4, on 2
            idle cores: 2.47x instead of 2.67x the time of K = 1, docs/performance.md "Training speed"), but on a
            busy machine a thread spinning for a core slows every call: opt in where cores are free.

    Returns: each member's last-iteration metrics.
    """
    _check_members(members, checkpointer)
    return _Loop(members, schedule, checkpointer, logger, progress, nthread, update_threads).run()


class _Loop:
    """``train_population``'s state and its parts: set up, resume, one iteration, select, save."""

    def __init__(self, members, schedule, checkpointer, logger, progress, nthread, update_threads):
        self.members, self.schedule, self.logger, self.progress = members, schedule, logger, progress
        self.K = len(members)
        self.sen, self.replay = members[0].sen_loss is not None, members[0].buffer is not None
        crew = _Alone if self.K == 1 else _Together
        self.crew = crew(members, checkpointer, nthread, update_threads)
        self.nets, self.env, self.policy = self.crew.nets, self.crew.env, self.crew.policy
        self.checkpointer, self.update_threads = self.crew.checkpointer, self.crew.update_threads
        # fused: one kernel per step instead of a few per parameter (same update, ~3x cheaper on CPU)
        # each update's parameters: what its optimizer steps and its gradient clip bounds (SEN moves the policy only)
        self.params = {"model_loss": self.nets.parameters("model_loss"), "sen_loss": self.nets.parameters("policy")}
        self.model_optim = torch.optim.Adam(self.params["model_loss"], lr=schedule.lr_model, fused=True)
        self.policy_optim = torch.optim.Adam(self.params["sen_loss"], lr=schedule.lr_policy, fused=True)
        self.stored = list(members[0].model_loss.in_keys)  # what the buffer keeps of a trajectory: what the model reads
        # A ring buffer that wraps overwrites slots a checkpoint still needs: it is saved with its data.
        self.wraps = self.replay and (members[0].buffer.storage.max_size
                                      < schedule.iterations * members[0].env.batch_size.numel())
        self.criteria = [_criteria(m) for m in members]
        self.best = [{c: _UNSELECTED for c in criteria} for criteria in self.criteria]
        self.metrics: list[dict] = [{} for _ in members]
        self.warmup_sen = None  # the warm-up's last SEN forward (its metrics)

    def run(self) -> list[dict]:
        start, saved = self.resume()
        for m in self.members:
            rewind(self.logger, m.name, start)  # what a killed run logged after its checkpoint is logged again
        remaining = self.schedule.iterations - start
        if remaining <= 0:
            self.keep_selected()  # a finished run: its choices into the modules of the criteria after the first
            self.crew.finished(saved)  # a population killed after its last save: the members' own files
            return [{} for _ in self.members]
        frames = self.env.batch_size.numel() * self.members[0].env.horizon
        # The collector steps the very policy object SEN updates (same process, same device), so no
        # weight synchronisation is needed between iterations.
        # device given: the collector then skips a device cast of its whole tensordict on every step; every
        # batch is one whole probe per system, so trajectory ids are not needed (and cost a copy per step)
        collector = Collector(self.env, self.policy, frames_per_batch=frames, total_frames=frames * remaining,
                              trust_policy=True, device=self.env.device, track_traj_ids=False,
                              auto_register_policy_transforms=False)  # policies here keep no state across steps
        if start:  # building the collector ran the policy once (exploration noise and all): back to the checkpoint's
            torch.set_rng_state(self.crew.member_states(saved)[0]["torch_rng"])
        bar = tqdm(total=self.schedule.iterations, initial=start, desc=self.crew.label, disable=not self.progress,
                   dynamic_ncols=True)
        try:
            collected = iter(collector)
            timeit.erase()
            if start == 0:
                self.snapshot(0)
            for iteration in range(start + 1, self.schedule.iterations + 1):
                self.iterate(iteration, collected)
                bar.update(1)
                bar.set_postfix({key: f"{v:.4g}" for key, v in self.members_mean().items()}, refresh=False)
                self.log(iteration)
                self.snapshot(iteration)
                last = iteration == self.schedule.iterations
                if last:
                    self.keep_selected()
                every = self.schedule.checkpoint_every
                if self.checkpointer is not None and (last or (every and iteration % every == 0)):
                    self.save(iteration, last)
        finally:
            bar.close()
            collector.shutdown()
        return self.metrics

    def resume(self) -> tuple[int, dict | None]:
        """Clear a killed run's leftover storage; load the checkpoint if there is one: (its iteration, it)."""
        resuming = self.checkpointer is not None and self.checkpointer.exists()
        for m in self.members:
            on_disk = self.replay and getattr(m.buffer.storage, "scratch_dir", None) is not None
            if m.checkpointer is not None and on_disk and (self.wraps or not resuming):
                # a storage no checkpoint reads in place (a fresh start's, or one refilled from the checkpoint's
                # copy) is a killed run's leftover: it goes, as torchrl will not write over it
                shutil.rmtree(replay_dump_dir(m.buffer), ignore_errors=True)
        if not resuming:
            return 0, None
        saved = self.checkpointer.load()
        states = self.crew.member_states(saved)
        for m, state in zip(self.members, states):
            m.checkpointer.apply(state, modules=m.modules, optimizers={}, env=m.env, buffer=m.buffer)
        self.nets.pull()
        self.nets.load_optimizer_states(self.model_optim, [s["optimizers"]["model"] for s in states])
        self.nets.load_optimizer_states(self.policy_optim, [s["optimizers"]["policy"] for s in states])
        self.best = [{**b, **s.get("extra", {}).get("selection", {})} for s, b in zip(states, self.best)]
        return saved["iteration"], saved

    def update(self, name, optimizer, data):
        with _threads(self.update_threads):
            optimizer.zero_grad(set_to_none=True)
            loss_td = self.nets.call(name, data)
            _loss_sum(loss_td).backward()
            self.nets.clip_grad_norm_(self.params[name], self.schedule.grad_clip)
            optimizer.step()
        return loss_td.detach()

    def iterate(self, iteration: int, collected) -> None:
        """One iteration: collect a probe of every system, update the encoder-decoder, then SEN."""
        members, K, crew = self.members, self.K, self.crew
        with timeit("collect"):
            batch = next(collected)
        batch = batch.exclude(keys.SYSTEM, (keys.NEXT, keys.SYSTEM))  # labels stay out of every loss and the buffer
        if iteration == 1:
            for k, m in enumerate(members):
                if m.on_first_batch is not None:
                    m.on_first_batch(crew.member_batch(batch, k))
            self.nets.pull()  # what on_first_batch set in a member's modules (its normaliser)
        with timeit("model"):
            if self.replay:
                for k, m in enumerate(members):
                    m.buffer.extend(crew.member_batch(batch, k).select(*self.stored))
                model_batch = crew.join([m.buffer.sample() for m in members])
            else:
                model_batch = batch
            model_td = self.update("model_loss", self.model_optim, model_batch)
        sen_td, sen_active = None, self.sen and iteration > self.schedule.warmup
        if sen_active:
            with timeit("sen"):
                sen_td = self.update("sen_loss", self.policy_optim, batch)
        elif self.sen:  # warm-up: no update; the embedding spread only where it is logged (the bar keeps the last)
            if self.warmup_sen is None or self.logs(iteration):
                with torch.no_grad():
                    self.warmup_sen = self.nets.call("sen_loss", batch)
            sen_td = self.warmup_sen
        reward = batch["next", keys.REWARD].reshape(K, -1).mean(1)
        for k, m in enumerate(members):
            self.metrics[k] = {f"{m.name}/{key}": v.reshape(K)[k].item() for td in (model_td, sen_td)
                               if td is not None for key, v in td.items() if v.numel() == K}
            self.metrics[k][f"{m.name}/task_reward"] = reward[k].item()
        if sen_active and self.schedule.select_every and iteration % self.schedule.select_every == 0:
            self.select(iteration)

    def select(self, iteration: int) -> None:
        """Label-free policy selection: remember each member's policy that scores lowest on each of
        its ``select`` criteria."""
        if not self.members[0].select:
            return
        self.nets.write_back()
        for k, m in enumerate(self.members):
            for c, (suffix, criterion, _) in self.criteria[k].items():
                score = float(criterion(m.policy))
                self.metrics[k][f"{m.name}/select{suffix}"] = score
                if score < self.best[k][c]["score"]:
                    self.best[k][c] = {"score": score, "iteration": iteration,
                                       "policy": {n: v.clone() for n, v in m.policy.state_dict().items()}}

    def keep_selected(self) -> None:
        self.nets.write_back()
        for k, m in enumerate(self.members):
            for c, (suffix, _, module) in self.criteria[k].items():
                if self.best[k][c]["policy"] is not None:
                    (m.policy if module is None else module).load_state_dict(self.best[k][c]["policy"])
                    self.metrics[k][f"{m.name}/selected_iteration{suffix}"] = self.best[k][c]["iteration"]
        self.nets.pull()  # a population's stack too: the last save writes it back into the members

    def members_mean(self) -> dict:
        """The progress bar's numbers: each metric's mean over the members."""
        short = [{key.rsplit("/", 1)[1]: v for key, v in d.items()} for d in self.metrics]
        return {key: sum(d[key] for d in short) / self.K for key in short[0]}

    def logs(self, iteration: int) -> bool:
        every = self.schedule.log_every
        return bool(every) and iteration % every == 0

    def log(self, iteration: int) -> None:
        if self.logger is None or not self.logs(iteration):
            return
        # the loop's mean seconds per phase since the last log, as torchrl's scripts log them (a
        # population's with its first member's metrics: they are the whole population's). Only the
        # phases that ran: torchrl's timers are process-wide, and another loop's phase (an earlier
        # variant's SEN) would be logged as 0 here or not, as the process had run it or not.
        prefix = f"{self.members[0].name}/time"
        ran = {key for key, total in timeit.todict(percall=False, prefix=prefix).items() if total > 0}
        rows = [{k: v for k, v in timeit.todict(prefix=prefix).items() if k in ran}, *self.metrics]
        timeit.erase()
        for row in rows:
            for key, value in row.items():
                self.logger.log_scalar(key, value, step=iteration)

    def snapshot(self, iteration: int) -> None:
        """Every ``snapshot_every`` iterations: each member's policy and encoder-decoder weights, as they are."""
        every = self.schedule.snapshot_every
        if not every or iteration % every or self.members[0].checkpointer is None:
            return
        self.nets.write_back()
        for m in self.members:
            atomic_save({"iteration": iteration, "policy": m.policy.state_dict(),
                         "model_loss": m.model_loss.state_dict()},
                        m.checkpointer.directory / "snapshots" / f"{iteration:06d}.pt")

    def save(self, iteration: int, last: bool) -> None:
        self.nets.write_back()
        snapshots = [m.checkpointer.snapshot(
            iteration=iteration, modules=m.modules, env=m.env, buffer=m.buffer, done=last,
            optimizers={"model": _MemberOptimizer(self.nets, self.model_optim, k),
                        "policy": _MemberOptimizer(self.nets, self.policy_optim, k)},
            extra={"selection": self.best[k]}, replay_data=self.wraps) for k, m in enumerate(self.members)]
        self.crew.write(snapshots, last)


class _Alone:
    """How one member trains: on its own fleet, its own modules, into its own checkpoint."""

    def __init__(self, members, checkpointer, nthread, update_threads):
        m = members[0]
        self.nets = SingleModules({**m.modules, "sen_loss": m.sen_loss})
        self.env, self.policy, self.checkpointer, self.label = m.env, m.policy, m.checkpointer, m.name
        self.update_threads = None  # torch's own setting: one member's small products gain nothing from more

    def member_batch(self, td, k):
        return td

    def join(self, samples):
        return samples[0]

    def member_states(self, saved):
        return [saved]

    def write(self, snapshots, last):
        atomic_save(snapshots[0], self.checkpointer.path)

    def finished(self, saved):
        """Nothing: the member's checkpoint is its own file."""


class _Together:
    """How K members train as one batch: one ``PopulationFleet``, their networks stacked, one
    checkpoint of the whole population until the end, when each member's own file is written."""

    def __init__(self, members, checkpointer, nthread, update_threads):
        self.members, self.update_threads = members, update_threads
        sen = members[0].sen_loss is not None
        self.nets = StackedModules([{**m.modules, **({"sen_loss": m.sen_loss} if sen else {})} for m in members])
        self.env, self.policy = PopulationFleet([m.env for m in members], nthread=nthread), StackedPolicy(self.nets)
        self.checkpointer, self.label = checkpointer, f"{members[0].name} x{len(members)}"

    def member_batch(self, td, k):
        return td[k]

    def join(self, samples):
        return torch.stack(samples)

    def member_states(self, saved):
        return saved["members"]

    def write(self, snapshots, last):
        atomic_save({**snapshots[0], "builds": {}, "state_dicts": {}, "members": snapshots}, self.checkpointer.path)
        if last:
            _write_members(self.members, snapshots, self.checkpointer)

    def finished(self, saved):
        _write_members(self.members, saved["members"], self.checkpointer)


@contextmanager
def _threads(n: int | None):
    """torch's intra-op threads set to ``n`` inside (None: unchanged; 0: every core this process may use)."""
    if n is None:
        yield
        return
    before = torch.get_num_threads()
    torch.set_num_threads(n or len(os.sched_getaffinity(0)))
    try:
        yield
    finally:
        torch.set_num_threads(before)


_UNSELECTED = {"score": float("inf"), "policy": None, "iteration": None}


def _criteria(member: Member) -> dict[str, tuple[str, Callable, torch.nn.Module | None]]:
    """``{name: (metric suffix, criterion, where its choice goes)}``: a lone criterion is named
    "select"; the first's choice goes into the member's policy (None) under the metric names of a
    lone one, another's into its ``selected`` module, its metrics suffixed ``_<name>``."""
    select = member.select
    if select is None:
        return {}
    if callable(select):
        select = {"select": select}
    names, selected = list(select), dict(member.selected or {})
    if sorted(selected) != sorted(names[1:]):
        raise ValueError(f"member {member.name!r}: selected names {sorted(selected)}, the criteria of select after "
                         f"the first are {names[1:]}: give a module for each of them")
    return {n: ("" if i == 0 else f"_{n}", select[n], None if i == 0 else selected[n]) for i, n in enumerate(names)}


def _check_members(members: list[Member], checkpointer) -> None:
    if not members:
        raise ValueError("train_population needs at least one member")
    for field in ("sen_loss", "buffer", "checkpointer", "on_first_batch", "select", "selected"):
        given = [getattr(m, field) is not None for m in members]
        if any(given) and not all(given):
            raise ValueError(f"members differ in whether they have a {field}: {given}")
    names = [m.name for m in members]
    if len(set(names)) != len(names):
        raise ValueError(f"members need distinct names (their metric prefixes), got {names}")
    if len(members) > 1 and (members[0].checkpointer is None) != (checkpointer is None):
        raise ValueError("a population with member checkpointers needs its own checkpointer, and only then")


def _write_members(members: list[Member], snapshots: list[dict], population: Checkpointer) -> None:
    """Each member's own checkpoint, from the population's done one: what ``train`` alone would have
    written. The population's file then goes: everything it held is in the members' files."""
    for m, snapshot in zip(members, snapshots):
        atomic_save(snapshot, m.checkpointer.path)
    population.path.unlink()
