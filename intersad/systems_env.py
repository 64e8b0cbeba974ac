"""``SystemsEnv``: a pool of N black-box systems, probed B at a time for T steps.

This is the torchrl ``EnvBase`` every fleet in the project derives from (robot bodies, recommender
users). It owns what is common to all of them: which systems occupy the B probing slots, the
probing horizon T, observation noise, the ground-truth labels and the system index that travel
under ``keys.SYSTEM`` (never read by training), action validation and seeding. A subclass only
simulates: ``_reset_systems`` and ``_step_systems``.

Its slot interface (``choose_slots``, ``restart``, ``observe``, ``observe_reward``, ``check_action``,
``share_slot_state``) is a reset and a step taken apart: what drives several envs at once
(``intersad.population.PopulationFleet``, one physics call for K fleets) calls instead of
``reset``/``step``, so that each env still draws what it draws alone.

It must not know about policies, encoders or detectors.
"""

from __future__ import annotations

import math

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from intersad import keys


class SystemsEnv(EnvBase):
    """Base class of a batched environment whose batch entries are distinct systems.

    Args:
        labels: bool tensor ``[N]``, True for anomalous systems (evaluation only).
        obs_dim: size of the observed state.
        action_low, action_high: bounds of the action (tensors or floats), broadcast to ``[act_dim]``.
        action_dim: size of the action.
        num_probe: B, how many systems one reset probes (default: all N, in fleet order).
            With B < N each reset draws B distinct systems at random (seeded).
        horizon: T, steps per probe; the episode is truncated after T steps.
        obs_noise: sigma of the Gaussian noise added to every observed state.
        seed: seeds the slot draws, the noise and the subclass's own randomness.
        reward_anomaly: optional reward-anomaly mechanism (see ``intersad.reward_anomalies``): an object
            with ``anomalous`` (bool ``[N]``, ORed into ``labels``), ``reset(system_index, slots,
            generator)`` called when systems enter slots, and ``__call__(reward [B], system_index [B],
            step [B], generator) -> reward [B]`` applied to every step's reward. It models what the
            observer of a system receives, so it sits in the environment, not in training.
    """

    batch_locked = True

    def __init__(
        self,
        *,
        labels: torch.Tensor,
        obs_dim: int,
        action_dim: int,
        action_low=-1.0,
        action_high=1.0,
        num_probe: int | None = None,
        horizon: int = 10,
        obs_noise: float = 0.0,
        seed: int | None = 0,
        device: str = "cpu",
        reward_anomaly=None,
        system_ids=None,
    ):
        labels = torch.as_tensor(labels, dtype=torch.bool)
        if reward_anomaly is not None:
            if reward_anomaly.anomalous.shape != labels.shape:
                raise ValueError(
                    f"reward_anomaly.anomalous has shape {tuple(reward_anomaly.anomalous.shape)}, "
                    f"expected one flag per system {tuple(labels.shape)}"
                )
            labels = labels | reward_anomaly.anomalous
        if labels.ndim != 1 or labels.numel() == 0:
            raise ValueError(f"labels must be a non-empty 1-d bool tensor, got shape {tuple(labels.shape)}")
        num_systems = labels.numel()
        num_probe = num_systems if num_probe is None else int(num_probe)
        if not 1 <= num_probe <= num_systems:
            raise ValueError(f"num_probe={num_probe} must be in [1, num_systems={num_systems}]")
        if horizon < 1:
            raise ValueError(f"horizon={horizon} must be >= 1")
        if obs_noise < 0 or obs_noise != obs_noise:
            raise ValueError(f"obs_noise={obs_noise} must be a non-negative float")
        system_ids = torch.arange(num_systems) if system_ids is None else torch.as_tensor(system_ids, dtype=torch.int64)
        if system_ids.shape != labels.shape:
            raise ValueError(f"system_ids has shape {tuple(system_ids.shape)}, "
                             f"expected one id per system {tuple(labels.shape)}")
        super().__init__(device=device, batch_size=torch.Size([num_probe]))
        self.labels = labels
        self.system_ids = system_ids
        self.num_systems = num_systems
        self.num_probe = num_probe
        self.horizon = int(horizon)
        self.obs_noise = float(obs_noise)
        self.reward_anomaly = reward_anomaly
        self._generator = torch.Generator().manual_seed(0)
        self._slots = torch.arange(num_probe)  # which system sits in each probing slot
        self._steps = torch.zeros(num_probe, dtype=torch.int64)
        self._unstable = torch.zeros(num_probe, dtype=torch.bool)
        self._make_specs(obs_dim, action_dim, action_low, action_high)
        if seed is not None:
            self.set_seed(seed)

    # ------------------------------------------------------------------ subclass interface
    def _reset_systems(self, system_index: torch.Tensor, slots: torch.Tensor) -> torch.Tensor:
        """Put the systems ``system_index`` into probing ``slots``; return their clean states ``[len, obs_dim]``."""
        raise NotImplementedError

    def _step_systems(self, action: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Advance all B slots one control step under ``action [B, act_dim]``.

        Returns clean observations ``[B, obs_dim]``, rewards ``[B]`` and an ``unstable [B]`` bool
        mask of slots whose simulation diverged (their observation must still be finite).
        """
        raise NotImplementedError

    def _seed_systems(self, seed: int) -> None:
        """Seed the subclass's own randomness (reset distribution, stochastic responses)."""

    def rng_state(self) -> dict:
        """Every random state the environment draws from, for exact resumption of a run.

        A subclass with randomness of its own extends the dict (and ``set_rng_state``).
        """
        return {"generator": self._generator.get_state()}

    def set_rng_state(self, state: dict) -> None:
        self._generator.set_state(state["generator"])

    @property
    def episode_rng_state(self) -> dict:
        """The random state just before the latest reset.

        A collector resets a finished episode as soon as it ends, so between two batches the
        environment's state is already past the next episode's draws. Restoring this state and
        resetting replays that episode exactly: what a resumed run needs.
        """
        return self._episode_rng_state

    # ------------------------------------------------------------------ EnvBase
    def _make_specs(self, obs_dim, action_dim, low, high):
        B = self.batch_size
        low = torch.as_tensor(low, dtype=torch.float32).expand(action_dim)
        high = torch.as_tensor(high, dtype=torch.float32).expand(action_dim)
        self.action_spec = Bounded(low=low.expand(*B, action_dim), high=high.expand(*B, action_dim),
                                   shape=(*B, action_dim))
        self._action_shape = self.action_spec.shape
        self.observation_spec = Composite(
            {
                keys.OBS: Unbounded(shape=(*B, obs_dim)),
                keys.STEP_COUNT: Unbounded(shape=(*B, 1), dtype=torch.int64),
                keys.SYSTEM: Composite(
                    index=Unbounded(shape=B, dtype=torch.int64),
                    label=Unbounded(shape=B, dtype=torch.bool),
                    unstable=Unbounded(shape=B, dtype=torch.bool),
                    shape=B,
                ),
            },
            shape=B,
        )
        self.reward_spec = Unbounded(shape=(*B, 1))
        flag = Categorical(2, shape=(*B, 1), dtype=torch.bool)
        self.done_spec = Composite(
            {keys.DONE: flag.clone(), keys.TERMINATED: flag.clone(), keys.TRUNCATED: flag.clone()}, shape=B
        )

    def _set_seed(self, seed: int | None) -> None:
        seed = 0 if seed is None else int(seed)
        self._generator.manual_seed(seed)
        self._seed_systems(seed)

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        mask = None
        if tensordict is not None and "_reset" in tensordict.keys():
            mask = tensordict["_reset"].reshape(self.batch_size)
        slots, chosen = self.choose_slots(mask)
        return self.restart(slots, chosen, self._reset_systems(chosen, slots))

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict[keys.ACTION]
        self.check_action(action)
        obs, reward, unstable = self._step_systems(action)
        reward = self.observe_reward(reward)
        self._steps += 1
        self._unstable |= unstable
        return self._tensordict(self._fields(obs.to(torch.float32), reward=reward))

    # ------------------------------------------------------------------ slot interface
    def choose_slots(self, mask: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor]:
        """A reset's first half: the slots it restarts (``mask``, or all) and the systems they now hold."""
        self._episode_rng_state = self.rng_state()
        slots = torch.arange(self.num_probe) if mask is None else mask.nonzero().squeeze(-1)
        if self.num_probe == self.num_systems:
            # every system has its own slot: a reset restarts it in place
            chosen = torch.arange(self.num_systems) if mask is None else self._slots[slots]
        else:
            free = torch.ones(self.num_systems, dtype=torch.bool)
            keep = torch.ones(self.num_probe, dtype=torch.bool)
            keep[slots] = False
            free[self._slots[keep]] = False  # a system sits in one slot at a time
            pool = free.nonzero().squeeze(-1)
            chosen = pool[torch.randperm(pool.numel(), generator=self._generator)[: slots.numel()]]
        self._slots[slots] = chosen
        self._steps[slots] = 0
        self._unstable[slots] = False
        return slots, chosen

    def restart(self, slots: torch.Tensor, chosen: torch.Tensor, clean: torch.Tensor) -> TensorDictBase:
        """A reset's second half: the output once the systems ``chosen`` restarted in ``slots`` at the
        clean observations ``clean``, their reward anomaly reset and noise drawn."""
        obs = torch.empty(self.num_probe, self.observation_spec[keys.OBS].shape[-1])
        # index_copy_, not obs[slots] = ...: torch's 2-d index_put runs ~1000x slower on a busy 2-core machine
        obs.index_copy_(0, slots, clean.to(torch.float32))
        if self.reward_anomaly is not None:
            self.reward_anomaly.reset(chosen, slots, self._generator)
        return self._output(obs, reward=None)

    def observe_reward(self, reward: torch.Tensor) -> torch.Tensor:
        """What the observer receives of the slots' rewards ``[B]`` this step: the reward anomaly applied
        (before the step count advances), drawn from this env's generator."""
        if self.reward_anomaly is not None:
            reward = self.reward_anomaly(reward, self._slots, self._steps, self._generator)
        return reward

    @property
    def slot_state(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(system in each slot, steps taken, unstable)``, each ``[B]``: the bookkeeping a step updates."""
        return self._slots, self._steps, self._unstable

    def share_slot_state(self, slots: torch.Tensor, steps: torch.Tensor, unstable: torch.Tensor) -> None:
        """Keep the slot bookkeeping in the tensors given (views of a population's ``[K, B]`` rows), so
        that the population's one update per step is this env's too. Values as ``slot_state``'s."""
        for name, new, old in zip(("slots", "steps", "unstable"), (slots, steps, unstable), self.slot_state):
            if new.shape != old.shape or new.dtype != old.dtype:
                raise ValueError(f"share_slot_state: {name} is {new.dtype} {tuple(new.shape)}, "
                                 f"expected {old.dtype} {tuple(old.shape)}")
        self._slots, self._steps, self._unstable = slots, steps, unstable

    def check_action(self, action: torch.Tensor) -> None:
        """Refuse an action of the wrong shape or a non-finite one, naming the systems it was for."""
        expected = self._action_shape  # not self.action_spec: a spec lookup on every step
        if action.shape != expected:
            raise ValueError(f"{type(self).__name__}: action has shape {tuple(action.shape)}, "
                             f"expected {tuple(expected)}")
        if not torch.isfinite(action).all():
            bad = ~torch.isfinite(action).all(-1)
            systems = self.system_ids[self._slots[bad]].tolist()
            raise ValueError(f"{type(self).__name__}: non-finite action for systems {systems[:10]} (field 'action')")

    def _output(self, obs: torch.Tensor, reward: torch.Tensor | None) -> TensorDict:
        return self._tensordict(self._fields(obs, reward))

    def _tensordict(self, fields: dict) -> TensorDict:
        # on the env's device: torchrl casts a tensordict on any other device (None included) every step
        return TensorDict(fields, batch_size=self.batch_size, device=self.device)

    def _fields(self, obs: torch.Tensor, reward: torch.Tensor | None) -> dict:
        return step_fields(self.observe(obs), reward, self._steps, self.horizon, self.system_ids[self._slots],
                           self.labels[self._slots], self._unstable)

    def observe(self, obs: torch.Tensor) -> torch.Tensor:
        """What the observer sees of the clean states ``obs``: their noise drawn from this env's generator."""
        if self.obs_noise > 0:
            obs = torch.randn(obs.shape, generator=self._generator).mul_(self.obs_noise).add_(obs)
        return obs

    @property
    def system_index(self) -> torch.Tensor:
        """Which system (its ``system_ids`` entry) sits in each probing slot now."""
        return self.system_ids[self._slots]


def step_fields(obs: torch.Tensor, reward: torch.Tensor | None, steps: torch.Tensor, horizon: int,
                index: torch.Tensor, label: torch.Tensor, unstable: torch.Tensor) -> dict:
    """The fields of a systems env's output tensordict, for a batch of any shape (slots ``steps.shape``)."""
    truncated = (steps >= horizon).unsqueeze(-1)
    fields = {
        keys.OBS: obs,
        keys.STEP_COUNT: steps.clone().unsqueeze(-1),
        keys.SYSTEM: {"index": index, "label": label, "unstable": unstable.clone()},
        keys.DONE: truncated.clone(),
        keys.TRUNCATED: truncated,
        keys.TERMINATED: torch.zeros_like(truncated),
    }
    if reward is not None:
        fields[keys.REWARD] = torch.as_tensor(reward, dtype=torch.float32).reshape(*steps.shape, 1)
    return fields


def choose_anomalous(num_systems: int, ratio: float, seed: int = 0) -> torch.Tensor:
    """bool ``[num_systems]`` with exactly ``round(num_systems * ratio)`` (half up) True, at seeded places."""
    if num_systems < 1:
        raise ValueError(f"num_systems={num_systems} must be >= 1")
    if not 0.0 <= ratio <= 1.0:
        raise ValueError(f"ratio={ratio} must be in [0, 1]")
    count = math.floor(num_systems * ratio + 0.5)  # half up: Python's round(2.5) == 2 would surprise
    chosen = torch.randperm(num_systems, generator=torch.Generator().manual_seed(seed))[:count]
    mask = torch.zeros(num_systems, dtype=torch.bool)
    mask[chosen] = True
    return mask
