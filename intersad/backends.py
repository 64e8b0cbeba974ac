"""The physics behind a ``FleetEnv``: two backends of one interface, and a window on one of them.

A backend holds B probing slots over N compiled systems: ``reset(systems, slots, states)`` puts
the ``systems`` into ``slots`` at the FULLPHYSICS ``states`` and returns their observations;
``step(action [B, act_dim])`` advances every slot one control step and returns observations
``[B, obs_dim]``, rewards ``[B]`` and the slots whose simulation diverged (frozen at their last
finite state); ``physics_state()`` returns the slots' FULLPHYSICS states ``[B, nstate]``.

- ``FastBackend``: all slots in one persistent ``mujoco.batch.Batch``, advanced natively in threads
  in one call per control step; observation and reward computed in batch by the ``Body``.
- ``ReferenceBackend``: one dm_control ``control.Environment`` per system running the suite task's
  own observation and reward, each wrapped by TorchRL's ``DMControlWrapper``, inside a ``SerialEnv``.
- ``BackendWindow``: B slots and N systems of a larger ``FastBackend`` (a population's member).

Both start from the same states and agree to 1e-14 (``tests/test_fleet.py``).
"""

from __future__ import annotations

import copy
import ctypes
import functools
import sys

import mujoco
import numpy as np
import torch
from mujoco.batch import Batch, SimulationError
from tensordict import TensorDict

from intersad import keys
from intersad.body_contract import FULLPHYSICS, Body, Layout, Readout

# MuJoCo resets a diverged system (bad qpos/qvel/qacc) to its initial state with time = 0. The fast
# backend keeps its clocks 1 s ahead, so a clock that went backwards marks such a reset.
_CLOCK_OFFSET = 1.0


def step_backend(sim, action: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """One control step of a backend's probed systems: float32 observations and rewards, unstable flags."""
    obs, reward, unstable = sim.step(action.detach().cpu().numpy().astype(np.float64))
    # cast in numpy: a torch op costs ~10x more than numpy's right after a physics step
    obs, reward = obs.astype(np.float32), reward.astype(np.float32)
    return torch.from_numpy(obs), torch.from_numpy(reward), torch.from_numpy(unstable)


# ---------------------------------------------------------------------------- fast backend
def _models_without_actuation(models) -> list[mujoco.MjModel]:
    """Per model, a copy with actuation disabled: dm_control's after-reset forward runs that way."""
    copies = {}
    for m in models:
        if id(m) not in copies:
            copies[id(m)] = copy.copy(m)
            copies[id(m)].opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_ACTUATION)
    return [copies[id(m)] for m in models]


def _state_columns(model: mujoco.MjModel, spec: int,
                   within: int = int(mujoco.mjtState.mjSTATE_INTEGRATION)) -> np.ndarray:
    """Columns of the ``spec`` components inside a ``within`` state vector (components sit in bit order)."""
    cols, at = [], 0
    for bit in (1 << k for k in range(within.bit_length())):
        if within & bit:
            n = mujoco.mj_stateSize(model, bit)
            if spec & bit:
                cols.extend(range(at, at + n))
            at += n
    return np.asarray(cols, dtype=np.intp)


def _release_freed_memory(libc=ctypes.CDLL(None) if sys.platform.startswith("linux") else None) -> None:
    """Hand back to the OS what a freed fleet held (~0.15 MB of MjData per system). glibc keeps it
    in a heap the next fleet's allocations do not reuse: a process that builds test fleets one
    after another (an evaluation of 100 training snapshots) grew ~150 MB per 1000-walker fleet."""
    trim = getattr(libc, "malloc_trim", None)
    if trim is not None:
        trim(0)


class FastBackend:
    """All probed systems in one persistent ``mujoco.batch.Batch``; task computed in batch.

    Each slot keeps its own ``MjData``, as each dm_control ``Environment`` does, and a step ends by
    computing the position/velocity stages at the state reached (``stage=mjSTAGE_VEL``): what
    dm_control's step does after its substeps, and what the next step starts from, so the sensors
    read at the reached state cost no extra pass.
    """

    def __init__(self, body: Body, layout: Layout, models, frame_skip: int, num_probe: int, nthread: int):
        _release_freed_memory()  # what fleets freed before this one held
        self.body, self.layout, self.models, self.frame_skip, self.nthread = body, layout, models, frame_skip, nthread
        self.models_reset = _models_without_actuation(models)
        self.batch = Batch(models[0], nsim=num_probe, nthread=nthread, persistent=True)
        self.slot_models = [models[0]] * num_probe
        self.batch.set_models(self.slot_models)
        self.full = _state_columns(models[0], FULLPHYSICS)  # the batch's state rows hold every integration component
        self.ctrl, self.sensordata = self.batch.bind("ctrl"), self.batch.bind("sensordata")
        self.frozen = np.zeros(num_probe, dtype=bool)
        self.last = np.zeros((num_probe, layout.nstate))  # the FULLPHYSICS state and readings last observed
        self.last_sensordata = np.zeros((num_probe, models[0].nsensordata))

    def _readout(self, state, sensordata):
        r = Readout(self.layout, state, sensordata)
        return self.body.observation(r), self.body.reward(r)

    def reset(self, systems: np.ndarray, slots: np.ndarray, states: np.ndarray) -> np.ndarray:
        b, ids = self.batch, slots.astype(np.int32)
        resetting = self.slot_models.copy()
        for s, i in zip(slots.tolist(), systems.tolist()):
            resetting[s], self.slot_models[s] = self.models_reset[i], self.models[i]
        b.set_models(resetting)
        b.reset(ids, stage=mujoco.mjtStage.mjSTAGE_NONE)
        states = states.copy()
        states[:, self.layout.time] += _CLOCK_OFFSET
        b.state[np.ix_(ids, self.full)] = states
        failed = self._forward(ids)  # dm_control's after-reset mj_forward: the readings at reset
        sensordata = self.sensordata[ids]
        b.set_models(self.slot_models)
        failed |= self._forward(ids, stage=mujoco.mjtStage.mjSTAGE_VEL)  # where the next step starts from
        # a system MuJoCo cannot even start (its first forward raises) is frozen at its initial state,
        # with no readings, and goes unstable at its first step
        bad = np.isin(ids, sorted(failed))
        sensordata[bad] = 0.0
        self.last[slots], self.last_sensordata[slots], self.frozen[slots] = states, sensordata, bad
        obs, _ = self._readout(states, sensordata)
        return obs

    def _forward(self, ids: np.ndarray, **kw) -> set:
        """``Batch.forward`` on the slots ``ids``; returns the slots MuJoCo raised on (the others are done)."""
        try:
            self.batch.forward(ids, **kw)
        except SimulationError as e:
            return set(np.asarray(e.ids).tolist())
        return set()

    def step(self, action: np.ndarray):
        b = self.batch
        self.ctrl[:] = action
        bad = self.frozen.copy()
        ids = None if not bad.any() else np.flatnonzero(~bad).astype(np.int32)
        try:
            b.step(ids, nstep=self.frame_skip, stage=mujoco.mjtStage.mjSTAGE_VEL)
        except SimulationError as e:  # those kept their state; treat them as diverged
            bad[e.ids] = True
        state, sensordata = b.state[:, self.full], self.sensordata.copy()
        t = self.layout.time.start
        bad |= ((state[:, t] < self.last[:, t])  # MuJoCo reset a diverged system
                | ~np.isfinite(state).all(1) | ~np.isfinite(sensordata).all(1))
        if bad.any():
            state[bad], sensordata[bad] = self.last[bad], self.last_sensordata[bad]
        obs, reward = self._readout(state, sensordata)
        wrong = ~np.isfinite(obs).all(1) | ~np.isfinite(reward)
        if wrong.any():  # a finite state the task still cannot read: freeze it too
            bad |= wrong
            state[bad], sensordata[bad] = self.last[bad], self.last_sensordata[bad]
            obs, reward = self._readout(state, sensordata)
        self.last, self.last_sensordata, self.frozen = state, sensordata, bad
        return obs, reward, bad.copy()

    def physics_state(self) -> np.ndarray:
        state = self.last.copy()
        state[:, self.layout.time] -= _CLOCK_OFFSET
        return state


# ---------------------------------------------------------------------------- reference backend
def _dm_classes():
    """dm_control classes of the reference backend (imported lazily: only it needs them)."""
    from dm_control.rl import control
    from dm_control.suite import base

    class ReplayTask(base.Task):
        """The suite task, started from a state the fleet chose and frozen if it diverges."""

        def __init__(self, task):
            super().__init__(random=0)
            self.task, self.initial_state, self.unstable, self._saved = task, None, False, None

        def initialize_episode(self, physics):
            if self.initial_state is not None:
                physics.set_state(self.initial_state, sig=FULLPHYSICS)
            self.unstable = False
            super().initialize_episode(physics)

        def before_step(self, action, physics):
            self._saved = (physics.get_state(sig=FULLPHYSICS), physics.data.sensordata.copy(),
                           physics.data.warning.number.copy())
            self.task.before_step(action, physics)

        def after_step(self, physics):  # also called by base.Task.initialize_episode, with nothing saved
            saved, self._saved = self._saved, None
            if saved is not None and (self.unstable or (physics.data.warning.number > saved[2]).any()
                                      or physics.data.time < saved[0][0]  # MuJoCo reset it
                                      or not np.isfinite(physics.get_state(sig=FULLPHYSICS)).all()):
                self.unstable = True
                physics.set_state(saved[0], sig=FULLPHYSICS)
                physics.forward()
                physics.data.sensordata[:] = saved[1]  # the readings as they were last observed
            self.task.after_step(physics)

        def get_observation(self, physics):
            return self.task.get_observation(physics)

        def get_reward(self, physics):
            return self.task.get_reward(physics)

    class FleetEnvironment(control.Environment):
        """A control.Environment whose physics warnings flag the system instead of raising."""

        def step(self, action):
            with self.physics.suppress_physics_errors():
                return super().step(action)

    return ReplayTask, FleetEnvironment


class ReferenceBackend:
    """One dm_control environment per system, the canonical TorchRL path: DMControlWrapper in a SerialEnv."""

    def __init__(self, body: Body, layout: Layout, models, frame_skip: int, num_probe: int):
        from dm_control.mujoco import wrapper
        from dm_control.rl.control import FLAT_OBSERVATION_KEY
        from torchrl.envs import DMControlWrapper, SerialEnv

        ReplayTask, FleetEnvironment = _dm_classes()
        copies = {}  # per distinct model: dm_control flips its disable flags while resetting
        self.tasks, self.dm_envs, makers = [], [], []
        for m in models:
            physics = body.dm_physics.from_model(wrapper.MjModel(copies.setdefault(id(m), copy.copy(m))))
            task = ReplayTask(body.dm_task(random=0))
            env = FleetEnvironment(physics, task, n_sub_steps=frame_skip, flat_observation=True)
            self.tasks.append(task)
            self.dm_envs.append(env)
            makers.append(functools.partial(DMControlWrapper, env))
        self.n, self.nu, self.obs_key = len(models), models[0].nu, FLAT_OBSERVATION_KEY
        self.env = SerialEnv(self.n, makers)
        self.slot_systems = np.arange(num_probe)

    def reset(self, systems: np.ndarray, slots: np.ndarray, states: np.ndarray) -> np.ndarray:
        for i, state in zip(systems.tolist(), states):
            self.tasks[i].initial_state = state
        self.slot_systems[slots] = systems
        # Rows are picked in numpy: torch's 2-d indexing is ~1000x slower on a busy 2-core machine.
        mask = np.zeros((self.n, 1), dtype=bool)
        mask[systems] = True
        out = self.env.reset(TensorDict({"_reset": torch.from_numpy(mask)}, batch_size=[self.n]))
        return out[self.obs_key].numpy()[systems]

    def step(self, action: np.ndarray):
        rows = self.slot_systems
        full = np.zeros((self.n, self.nu))
        full[rows] = action
        stepping = np.zeros(self.n, dtype=bool)
        stepping[rows] = True
        # "_step": SerialEnv's partial step, only the probed systems advance
        td = TensorDict({keys.ACTION: torch.from_numpy(full), "_step": torch.from_numpy(stepping)}, batch_size=[self.n])
        out = self.env.step(td)[keys.NEXT]
        unstable = np.array([self.tasks[i].unstable for i in rows.tolist()])
        return out[self.obs_key].numpy()[rows], out[keys.REWARD].numpy()[rows, 0], unstable

    def physics_state(self) -> np.ndarray:
        return np.stack([self.dm_envs[i].physics.get_state(sig=FULLPHYSICS) for i in self.slot_systems.tolist()])


# ---------------------------------------------------------------------------- a window on a backend
class BackendWindow:
    """B slots and N systems of a larger ``FastBackend``: slots ``slot0 ..`` and systems ``system0 ..``
    of it. A population's member fleet runs on one (``intersad.population.PopulationFleet``): the
    population steps the whole backend at once; the member may reset its own slots alone."""

    def __init__(self, shared: FastBackend, slot0: int, system0: int, num_probe: int):
        self.shared, self.slot0, self.system0, self.num_probe = shared, slot0, system0, num_probe

    def reset(self, systems, slots, states):
        return self.shared.reset(systems + self.system0, slots + self.slot0, states)

    def step(self, action):
        raise RuntimeError("a PopulationFleet member is stepped by its population, not on its own")

    def physics_state(self):
        return self.shared.physics_state()[self.slot0:self.slot0 + self.num_probe]


BACKEND_CLASSES = {"fast": FastBackend, "reference": ReferenceBackend}  # FleetEnv(backend=...)
