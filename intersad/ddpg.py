"""DDPG (Lillicrap et al., 2016): the probing policy of the DDPG-iForest baseline.

The baseline learns a policy that maximises the body's task reward over the training fleet, then
probes every test system with it (deterministically) and scores the trajectories with iForest. This
module is the training part, composed of torchrl pieces in the style of torchrl's
``sota-implementations/ddpg``: a ``ValueOperator`` critic, ``DDPGLoss`` (TD(0) targets from target
networks) with ``SoftUpdate``, Gaussian or Ornstein-Uhlenbeck exploration, a ``Collector`` that
probes B systems for T steps per iteration, and a transition replay buffer.

Episodes end by truncation at T, never by termination: ``DDPGLoss`` bootstraps on
``("next", "terminated")`` only, so the last step's target is still ``r + gamma * Q'(s', mu'(s'))``.
Only the keys the loss reads (``DDPGLoss.in_keys``) are stored, so the ``system`` sub-tree
(labels, indices) never reaches the buffer or the loss.

For reference, the authors' DDPG (``EPGT/DDPG_agent.py`` in their code) trained on one system at
a time with gamma 0.9, lr 1e-5 for both nets, batch 32, OU noise (sigma 0.2) and one update per
step; the defaults here are Lillicrap's / torchrl's instead.
"""

from __future__ import annotations

from typing import Callable

import torch
from tensordict.nn import TensorDictModule, TensorDictSequential
from torchrl import timeit
from torchrl.collectors import Collector
from torchrl.data import LazyMemmapStorage, TensorDictReplayBuffer
from torchrl.envs import EnvBase, InitTracker, TransformedEnv
from torchrl.modules import MLP, AdditiveGaussianModule, OrnsteinUhlenbeckProcessModule, ValueOperator
from torchrl.objectives import DDPGLoss, SoftUpdate
from tqdm import tqdm

from intersad import keys
from intersad.checkpoint import Checkpointer
from intersad.tracking import rewind


def make_critic(env: EnvBase, hidden=(400, 300)) -> ValueOperator:
    """Q(s, a): an MLP on ``[observation, action]`` (torchrl's ``ValueOperator``, out key ``state_action_value``)."""
    obs_dim = env.observation_spec[keys.OBS].shape[-1]
    act_dim = env.action_spec.shape[-1]
    net = MLP(in_features=obs_dim + act_dim, out_features=1, num_cells=list(hidden), activation_class=torch.nn.ReLU)
    return ValueOperator(net, in_keys=[keys.OBS, keys.ACTION])


def make_exploration(actor: TensorDictModule, env: EnvBase, kind: str = "gaussian", sigma: float = 0.1):
    """The behaviour policy ``actor + noise`` (projected onto the action bounds) and the env to collect with.

    ``"gaussian"``: N(0, sigma^2) per step. ``"ou"``: Lillicrap's Ornstein-Uhlenbeck process (theta 0.15,
    dt 1, scale sigma), restarted at every reset, which needs ``InitTracker``'s ``is_init`` flag.
    """
    spec = env.action_spec_unbatched
    if kind == "gaussian":
        noise = AdditiveGaussianModule(spec=spec, sigma_init=1.0, sigma_end=1.0, std=float(sigma))
    elif kind == "ou":
        noise = OrnsteinUhlenbeckProcessModule(
            spec=spec, eps_init=1.0, eps_end=1.0, theta=0.15, sigma=float(sigma), dt=1.0
        )
        env = TransformedEnv(env, InitTracker())
    else:
        raise ValueError(f"exploration must be 'gaussian' or 'ou', got {kind!r}")
    return TensorDictSequential(actor, noise), env


def make_loss(actor: TensorDictModule, critic: TensorDictModule, gamma: float = 0.99, tau: float = 0.005):
    """``DDPGLoss`` with target actor and critic, Polyak-averaged; TD(0) targets bootstrap unless ``terminated``."""
    loss = DDPGLoss(actor, critic, delay_actor=True, delay_value=True, use_prioritized_weights=False)
    loss.set_keys(reward=keys.REWARD, done=keys.DONE, terminated=keys.TERMINATED)
    loss.make_value_estimator(gamma=gamma)
    return loss, SoftUpdate(loss, tau=tau)


def make_replay_buffer(size: int, batch_size: int) -> TensorDictReplayBuffer:
    """Uniform transition replay (memory-mapped storage, in RAM under /dev/shm)."""
    return TensorDictReplayBuffer(storage=LazyMemmapStorage(size), batch_size=batch_size)


def train_ddpg(
    env: EnvBase,
    actor: TensorDictModule,
    *,
    iterations: int,
    gamma: float = 0.99,
    lr_actor: float = 1e-4,
    lr_critic: float = 1e-3,
    critic_weight_decay: float = 0.0,
    batch_size: int = 64,
    buffer_size: int = 1_000_000,
    exploration: str = "gaussian",
    exploration_sigma: float = 0.1,
    tau: float = 0.005,
    warmup_frames: int = 1000,
    updates_per_iteration: int | None = None,
    critic_hidden=(400, 300),
    seed: int = 0,
    progress: bool | Callable[[int, dict], None] = False,
    checkpointer: Checkpointer | None = None,
    checkpoint_every: int = 10,
    logger=None,
    name: str = "DDPG",
) -> TensorDictModule:
    """Train ``actor`` (OBS -> ACTION in the action bounds) by DDPG on ``env``'s reward; return it.

    Args:
        env: a batched ``SystemsEnv`` of B systems with horizon T (``env.horizon``). One iteration
            collects B*T frames: every slot probed once for a whole episode.
        actor: the deterministic policy, trained in place (also the policy the collector runs).
        iterations: collection iterations, warm-up included (``iterations * B * T`` frames in all).
        warmup_frames: the first frames are collected with uniform random actions, and updates start
            once the buffer holds ``max(warmup_frames, batch_size)`` transitions.
        updates_per_iteration: gradient steps (critic, actor, target update) per iteration; default
            B*T, one per collected transition, as in Lillicrap et al.
        exploration, exploration_sigma: ``"gaussian"`` or ``"ou"`` noise of that scale (see ``make_exploration``).
        critic_weight_decay: L2 on the critic (Lillicrap et al. used 1e-2).
        seed: seeds torch's global RNG (networks, noise, replay sampling) and the env.
        progress: ``True`` for a tqdm bar, or a callable ``(iteration, metrics)`` called every iteration
            with ``return`` (mean episode return of the batch, exploration on), ``frames``, ``updates``,
            ``loss_value``, ``loss_actor`` (these two once updates start) and ``time``.
        checkpointer: resumes from its checkpoint if there is one (exactly: networks, target networks,
            optimisers, replay contents, RNG states) and saves every ``checkpoint_every`` iterations
            and at the end; a finished checkpoint returns the trained actor at once.
        logger, name: a torchrl logger to which every iteration's metrics go as ``{name}/{metric}``
            (the seconds since the start as ``{name}/time/elapsed``); a resume cuts a CSV log back to
            its checkpoint first.

    Returns:
        ``actor`` itself, trained; it holds no exploration noise, so probing with it is deterministic.
    """
    for field, value in (("iterations", iterations), ("checkpoint_every", checkpoint_every)):
        if not (isinstance(value, int) and value >= 1):
            raise ValueError(f"{field} must be a positive int, got {value!r}")
    torch.manual_seed(seed)
    frames_per_batch = env.batch_size.numel() * int(env.horizon)
    updates_per_iteration = frames_per_batch if updates_per_iteration is None else int(updates_per_iteration)
    learner = _Learner(env, actor, critic_hidden, gamma, tau, exploration, exploration_sigma, buffer_size, batch_size,
                       lr_actor, lr_critic, critic_weight_decay)
    start, frames, updates, torch_rng = learner.restore(checkpointer, env)
    rewind(logger, name, start)
    if start >= iterations:
        return actor
    collector = learner.collector(frames_per_batch, iterations - start, max(0, warmup_frames - frames),
                                  seed=seed, torch_rng=torch_rng)
    log, clock = progress if callable(progress) else None, timeit(f"{name}/elapsed").start()
    bar = tqdm(total=iterations, initial=start, desc="DDPG", disable=progress is not True)
    for i, data in enumerate(collector, start=start):  # data: [B, T], one episode per slot
        frames += data.numel()
        metrics = {"return": data[keys.NEXT, keys.REWARD].sum(-2).mean().item(), "frames": frames,
                   **learner.learn(data, updates_per_iteration, max(warmup_frames, batch_size))}
        updates += updates_per_iteration if "loss_value" in metrics else 0
        metrics.update(updates=updates, time=clock.elapsed())
        _report(i, metrics, log, logger, name, bar)
        done = i + 1 == iterations
        if checkpointer is not None and (done or (i + 1) % checkpoint_every == 0):
            learner.save(checkpointer, env, i + 1, done, frames, updates)
    bar.close()
    collector.shutdown(close_env=False)
    return actor


def _report(i: int, metrics: dict, log, logger, name: str, bar) -> None:
    """Iteration ``i``'s metrics to the progress callable, the logger (``{name}/...``) and the bar."""
    if log is not None:
        log(i, metrics)
    if logger is not None:
        for key, value in metrics.items():
            logger.log_scalar(f"{name}/time/elapsed" if key == "time" else f"{name}/{key}", value, step=i + 1)
    bar.set_postfix({k: metrics[k] for k in ("return", "loss_value") if k in metrics}, refresh=False)
    bar.update()


class _Learner:
    """DDPG's parts around ``actor``: critic and target networks, loss, exploration, transition replay,
    optimisers; ``update(batch)`` is one gradient step of each network and the target update."""

    def __init__(self, env, actor, critic_hidden, gamma, tau, exploration, exploration_sigma, buffer_size,
                 batch_size, lr_actor, lr_critic, critic_weight_decay):
        critic = make_critic(env, critic_hidden)
        self.loss, self.target_update = make_loss(actor, critic, gamma=gamma, tau=tau)
        # What DDPGLoss reads (obs, action, next obs / reward / done / terminated), less the next action,
        # which the target actor recomputes.
        recomputed = {(keys.NEXT, k) for k in actor.out_keys}
        self.transition_keys = [k for k in self.loss.in_keys if k not in recomputed]
        if any(keys.SYSTEM in (k if isinstance(k, tuple) else (k,)) for k in self.transition_keys):
            raise ValueError(f"the actor or critic reads the {keys.SYSTEM!r} sub-tree: {self.transition_keys}")
        self.explore, self.collect_env = make_exploration(actor, env, exploration, exploration_sigma)
        self.buffer = make_replay_buffer(buffer_size, batch_size)
        self.optim_actor = torch.optim.Adam(self.loss.actor_network_params.values(True, True), lr=lr_actor)
        self.optim_critic = torch.optim.Adam(
            self.loss.value_network_params.values(True, True), lr=lr_critic, weight_decay=critic_weight_decay
        )
        self.modules = {"policy": actor, "loss": self.loss}
        self.optimizers = {"actor": self.optim_actor, "critic": self.optim_critic}

    def restore(self, checkpointer, env) -> tuple[int, int, int, torch.Tensor | None]:
        """Everything from ``checkpointer``'s checkpoint, if there is one (networks, target networks,
        optimisers, replay contents, the env's and torch's RNG): ``(iteration, frames, updates, torch RNG)``."""
        if checkpointer is None or not checkpointer.exists():
            return 0, 0, 0, None
        state = checkpointer.restore(modules=self.modules, optimizers=self.optimizers, env=env, buffer=self.buffer)
        return state["iteration"], state["extra"]["frames"], state["extra"]["updates"], state["torch_rng"]

    def save(self, checkpointer, env, iteration: int, done: bool, frames: int, updates: int) -> None:
        checkpointer.save(iteration=iteration, modules=self.modules, optimizers=self.optimizers, env=env,
                          buffer=self.buffer, done=done, replay_data=True, extra={"frames": frames, "updates": updates})

    def collector(self, frames_per_batch: int, iterations: int, random_frames: int, seed: int,
                  torch_rng: torch.Tensor | None) -> Collector:
        """The collector of ``iterations`` more batches, the first ``random_frames`` uniform random (warm-up).
        A fresh run seeds it with ``seed``; a resumed one puts torch's RNG back to ``torch_rng`` (building
        the collector ran the noisy policy once), its env continuing from the checkpoint's random state."""
        collector = Collector(self.collect_env, self.explore, frames_per_batch=frames_per_batch,
                              total_frames=iterations * frames_per_batch, init_random_frames=random_frames,
                              auto_register_policy_transforms=False)  # make_exploration adds what OU needs
        if torch_rng is None:
            collector.set_seed(seed)
        else:
            torch.set_rng_state(torch_rng)
        return collector

    def learn(self, data, updates: int, min_size: int) -> dict:
        """Store a batch's transitions; then, once the buffer holds ``min_size``, ``updates`` updates:
        their mean losses (nothing before)."""
        self.buffer.extend(data.select(*self.transition_keys).reshape(-1))
        if updates <= 0 or len(self.buffer) < min_size:
            return {}
        losses = [self.update(self.buffer.sample()) for _ in range(updates)]
        return dict(zip(("loss_value", "loss_actor"), torch.tensor(losses).mean(0).tolist()))

    def update(self, batch) -> tuple[float, float]:
        loss_value, _ = self.loss.loss_value(batch)
        self.optim_critic.zero_grad()
        loss_value.backward()
        self.optim_critic.step()
        loss_actor, _ = self.loss.loss_actor(batch)
        self.optim_actor.zero_grad()
        loss_actor.backward()
        self.optim_actor.step()
        self.target_update.step()
        return loss_value.item(), loss_actor.item()
