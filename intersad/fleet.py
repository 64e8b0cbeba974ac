"""``FleetEnv``: N MuJoCo bodies, normal and defective, probed B at a time as one TorchRL env.

Every system is the body's spec, edited by its defect (if any) and by manufacturing tolerance (if
asked), compiled once; identical systems share one ``MjModel``. The physics runs on one of two
backends of the same interface, started from the same states (``intersad.backends``): "fast"
(default; every probed system in one ``mujoco.batch.Batch``, one native call per control step) or
"reference" (one dm_control ``control.Environment`` per system, the suite task's own observation
and reward, in TorchRL's ``SerialEnv``).

A system whose simulation diverges is frozen at its last finite state and flagged under
``keys.UNSTABLE``; the rest of the fleet goes on. This module must not know about policies,
training or detectors; labels travel only under ``keys.SYSTEM`` (``SystemsEnv`` does that).
"""

from __future__ import annotations

import copy
import functools
import os
from typing import Sequence

import mujoco
import numpy as np
import torch

from intersad.backends import BACKEND_CLASSES, step_backend
from intersad.body_contract import (
    FULLPHYSICS,
    MASS_MODES,
    RESETS,
    Body,
    Layout,
    Readout,
    as_body,
    dm_control_state,
    paper_joint_qpos,
    paper_states,
)
from intersad.defect_edits import Defect, DefectError, as_defect
from intersad.systems_env import SystemsEnv, choose_anomalous

BACKENDS = tuple(BACKEND_CLASSES)

_SIZE_FIELDS = ("nq", "nv", "nu", "na", "nbody", "njnt", "ngeom", "nsite", "nsensor", "nsensordata",
                "ntendon", "neq", "nmocap", "nuserdata", "nplugin")


def _signature(model: mujoco.MjModel) -> dict[str, int]:
    sig = {f: int(getattr(model, f)) for f in _SIZE_FIELDS}
    sig["nstate"] = mujoco.mj_stateSize(model, FULLPHYSICS)
    return sig


@functools.lru_cache(maxsize=64)
def compile_system(body: Body, defect: Defect | None, mass: str) -> mujoco.MjModel:
    """The compiled model of ``body`` with ``defect``; cached, so every identical system shares it."""
    return body.compile(defect, mass=mass)


def build_system(body: Body, defect: Defect | None, mass: str, reference: dict[str, int], where: str = "",
                 perturb=None) -> mujoco.MjModel:
    """Compile ``body`` with ``defect`` (``mass`` unless the defect sets its own) and check that its size
    signature equals ``reference``; a failure is a ``DefectError`` naming the defect, the body and ``where``."""
    what = f"defect {defect.name!r} on {body.name}" if defect else (
        f"tolerance on {body.name}" if perturb else f"body {body.name!r}")
    mass = (defect.mass if defect else None) or mass
    try:
        if perturb is None:
            model = compile_system(body, defect, mass)
        else:
            model = body.compile(defect, mass=mass, perturb=perturb)
    except (DefectError, ValueError) as e:
        raise DefectError(f"{what}{where}: {e}") from e
    sig = _signature(model)
    changed = {k: (reference[k], v) for k, v in sig.items() if v != reference[k]}
    if changed:
        raise DefectError(
            f"{what}{where} changes the model's size signature "
            f"{', '.join(f'{k} {a} -> {b}' for k, (a, b) in changed.items())}: the fast backend batches only "
            f"models of identical sizes; edit parameters, do not add or remove elements")
    return model


def _check_settings(body: Body, systems: list, reset: str, mass: str, backend: str, tolerance: float) -> None:
    if reset not in RESETS:
        raise ValueError(f"reset={reset!r} must be one of {RESETS}")
    if mass not in MASS_MODES:
        raise ValueError(f"mass={mass!r} must be one of {MASS_MODES}")
    if backend not in BACKENDS:
        raise ValueError(f"backend={backend!r} must be one of {BACKENDS}")
    if not 0 <= tolerance < 1:
        raise ValueError(f"tolerance={tolerance} must be in [0, 1)")
    if tolerance > 0 and any(isinstance(d, Body) for d in systems):
        raise ValueError("tolerance > 0 with systems given as bodies of their own: spread them in their files")
    if (reset == "dm_control" or backend == "reference") and (body.dm_task is None or body.dm_physics is None):
        raise ValueError(f"body {body.name!r} has no dm_task/dm_physics: "
                         f"reset='dm_control' and backend='reference' need them")


def _spread(systems: list, tolerance: float, tolerance_of: Defect | None) -> Defect | None:
    """The defect whose parameters manufacturing tolerance spreads: given, else the fleet's defects."""
    if tolerance_of is not None or tolerance == 0:
        return tolerance_of
    distinct = list(dict.fromkeys(d for d in systems if d is not None))
    if not distinct:
        raise ValueError("tolerance > 0 on a fleet without defects: pass tolerance_of (which parameters to spread)")
    return Defect(*distinct, name="tolerance")


def _frame_skip(body: Body, normal: mujoco.MjModel, control_timestep: float | None) -> int:
    if control_timestep is None:
        return body.frame_skip
    from dm_control.rl.control import compute_n_steps

    try:
        return compute_n_steps(control_timestep, normal.opt.timestep)
    except ValueError as e:
        raise ValueError(f"control_timestep={control_timestep} for body {body.name!r}: {e}") from None


def _action_bounds(body: Body, normal: mujoco.MjModel) -> tuple[torch.Tensor, torch.Tensor]:
    if normal.nu != body.action_dim or not normal.actuator_ctrllimited.all():
        raise ValueError(f"body {body.name!r}: action_dim={body.action_dim} with model.nu={normal.nu}; "
                         f"every actuator needs a ctrlrange (the action spec's bounds)")
    return tuple(torch.as_tensor(normal.actuator_ctrlrange[:, i], dtype=torch.float32) for i in (0, 1))


class FleetEnv(SystemsEnv):
    """A batched environment of N body systems, ``batch_size=[num_probe]``.

    Args:
        body: a ``Body`` (the shipped ones and MJCF files by name: ``components/registry.py``).
        systems: one entry per system: ``None`` (the nominal body), its defect (a ``Defect``, an
            edit or a list of edits), or a ``Body`` of its own (e.g. one MJCF file per robot) whose
            model has the nominal body's sizes. Labels are ``entry is not None`` unless given.
        labels: ``[N]`` bools, the systems known to be anomalous (for a fleet of ``Body`` entries).
        num_probe, horizon, obs_noise, seed, reward_anomaly, device: see ``SystemsEnv``.
        reset: "paper" (non-root joints at nominal + U(-0.1, 0.1), zero velocity) or "dm_control"
            (the suite task's own ``initialize_episode``, settling included).
        mass: "density" (thicker limbs are heavier) or "settotalmass" (the XML's total mass kept);
            a defect's own ``mass`` overrides it for its systems.
        tolerance: relative manufacturing spread: every system's ``tolerance_of`` parameters are
            multiplied by 1 + U(-tolerance, tolerance), seeded by ``tolerance_seed`` and the system id.
            Every system is then compiled on its own.
        tolerance_of: the defect whose parameters tolerance spreads (default: the fleet's defects).
        control_timestep: seconds per action (a multiple of the body's physics step); default the
            body's ``frame_skip``.
        backend: "fast" or "reference".
        nthread: threads of the fast backend (default: the CPUs this process may use). It keeps one
            ``MjData`` per probing slot, ~0.2 MB each (a 1000-system fleet: ~210 MB).
        system_ids: each system's index in the whole fleet (for shards; default ``arange(N)``).
        tolerance_seed: seeds the tolerance spread (default ``seed``), so shards rebuild the same systems.
        paired: ``n``: systems ``i`` and ``i + k n`` start every episode from the same initial state
            ("dm_control" reset: from the same random draws of the task's reset). A paired design: the
            response difference of two systems is then their bodies' alone, not their starts'
            (``intersad.sensitivity.PartSensitivity``). Default: independent starts.
    """

    def __init__(
        self,
        body: Body,
        systems: Sequence,
        *,
        labels: Sequence[bool] | None = None,
        num_probe: int | None = None,
        horizon: int = 10,
        obs_noise: float = 0.0,
        reset: str = "paper",
        mass: str = "density",
        tolerance: float = 0.0,
        tolerance_of: Defect | None = None,
        control_timestep: float | None = None,
        backend: str = "fast",
        seed: int | None = 0,
        reward_anomaly=None,
        nthread: int | None = None,
        system_ids: Sequence[int] | None = None,
        tolerance_seed: int | None = None,
        device: str = "cpu",
        paired: int | None = None,
    ):
        body = as_body(body)
        systems = [d if isinstance(d, Body) else as_defect(d) for d in systems]
        _check_settings(body, systems, reset, mass, backend, tolerance)
        if paired is not None and not (isinstance(paired, int) and 1 <= paired):
            raise ValueError(f"paired={paired!r} must be None or an int >= 1")
        ids = np.arange(len(systems)) if system_ids is None else np.asarray(system_ids, dtype=np.int64)
        tolerance_seed = (0 if seed is None else seed) if tolerance_seed is None else tolerance_seed
        tolerance_of = _spread(systems, tolerance, tolerance_of)
        normal = compile_system(body, None, mass)
        models = self._compile(body, systems, ids, normal, mass, tolerance, tolerance_of, tolerance_seed)
        frame_skip = _frame_skip(body, normal, control_timestep)
        low, high = _action_bounds(body, normal)
        labels = torch.tensor([d is not None for d in systems] if labels is None else list(labels), dtype=torch.bool)
        if labels.shape != (len(systems),):
            raise ValueError(f"labels: {tuple(labels.shape)} entries for {len(systems)} systems")
        super().__init__(labels=labels, obs_dim=body.obs_dim, action_dim=body.action_dim, action_low=low,
                         action_high=high, num_probe=num_probe, horizon=horizon, obs_noise=obs_noise, seed=None,
                         device=device, reward_anomaly=reward_anomaly, system_ids=torch.as_tensor(ids))
        self.body, self.systems, self.models, self.layout = body, systems, models, Layout(normal)
        # not "frame_skip": torchrl would wrap an env with that attribute in a FrameSkipTransform
        self.n_sub_steps, self.reset_mode, self.backend = frame_skip, reset, backend
        self.control_timestep = frame_skip * normal.opt.timestep
        self._config = dict(body=body, labels=labels.tolist(), num_probe=num_probe, horizon=horizon,
                            obs_noise=obs_noise, reset=reset, mass=mass, tolerance=tolerance, tolerance_of=tolerance_of,
                            control_timestep=control_timestep, backend=backend, seed=seed, nthread=nthread,
                            tolerance_seed=tolerance_seed, device=device, paired=paired)
        self._qpos0 = np.stack([m.qpos0 for m in models])
        self._paper_adr = paper_joint_qpos(normal, body.paper_joints)
        self._dm_physics: dict[int, object] = {}
        self._rng = np.random.default_rng(0)
        self.paired = paired
        if backend == "fast":
            nthread = len(os.sched_getaffinity(0)) if nthread is None else int(nthread)
            self._sim = BACKEND_CLASSES[backend](body, self.layout, models, frame_skip, self.num_probe, nthread)
        else:
            self._sim = BACKEND_CLASSES[backend](body, self.layout, models, frame_skip, self.num_probe)
        self._check_observation(normal)
        if seed is not None:
            self.set_seed(seed)

    # ------------------------------------------------------------------ building
    @staticmethod
    def _compile(body, systems, ids, normal, mass, tolerance, tolerance_of, tolerance_seed) -> list[mujoco.MjModel]:
        reference = _signature(normal)

        def build(defect, where, perturb=None):
            if isinstance(defect, Body):  # a system with a model of its own
                return build_system(defect, None, mass, reference, f" (system {where[0]} of the {body.name} fleet)")
            return build_system(body, defect, mass, reference, f" systems {where}", perturb)

        if tolerance == 0:
            variants = {}
            for i, d in enumerate(systems):
                variants.setdefault(d, []).append(int(ids[i]))
            built = {d: (normal if d is None else build(d, where[:10])) for d, where in variants.items()}
            return [built[d] for d in systems]
        models = []
        for i, d in enumerate(systems):
            rng = np.random.default_rng([tolerance_seed, int(ids[i])])
            models.append(build(d, [int(ids[i])], lambda spec, rng=rng: tolerance_of.perturb(spec, rng, tolerance)))
        return models

    def _check_observation(self, model: mujoco.MjModel) -> None:
        data = mujoco.MjData(model)
        mujoco.mj_forward(model, data)
        state = np.empty((1, self.layout.nstate))
        mujoco.mj_getState(model, data, state[0], FULLPHYSICS)
        readout = Readout(self.layout, state, data.sensordata[None].copy())
        obs, reward = self.body.observation(readout), self.body.reward(readout)
        if np.shape(obs) != (1, self.body.obs_dim) or np.shape(reward) != (1,):
            raise ValueError(f"body {self.body.name!r}: observation has shape {np.shape(obs)} "
                             f"(obs_dim={self.body.obs_dim}), reward {np.shape(reward)}; "
                             f"expected (n, obs_dim) and (n,)")

    # ------------------------------------------------------------------ SystemsEnv
    def _seed_systems(self, seed: int) -> None:
        self._rng = np.random.default_rng(seed)

    def rng_state(self) -> dict:
        return {**super().rng_state(), "reset": self._rng.bit_generator.state}

    def set_rng_state(self, state: dict) -> None:
        super().set_rng_state(state)
        self._rng.bit_generator.state = state["reset"]

    def _reset_systems(self, system_index: torch.Tensor, slots: torch.Tensor) -> torch.Tensor:
        systems = system_index.numpy()
        states = self.initial_states(systems)
        return torch.from_numpy(self._sim.reset(systems, slots.numpy(), states))

    def _step_systems(self, action: torch.Tensor):
        return step_backend(self._sim, action)

    def initial_states(self, systems: np.ndarray) -> np.ndarray:
        """The FULLPHYSICS states the ``systems`` (indices into this fleet) start a probe from, drawn
        from this fleet's reset stream (``reset``: "paper" or "dm_control"; ``paired``)."""
        if self.paired is not None:  # one draw per pair index, shared by the systems of that index
            pair = np.asarray(systems) % self.paired
            if self.reset_mode == "paper":  # the shared draws' offsets from nominal, on each system's nominal pose
                states = paper_states(np.zeros((self.paired, self._qpos0.shape[1])), self.layout, self._paper_adr,
                                      self._rng)[pair]
                states[:, self.layout.qpos] += self._qpos0[systems]
                return states
            seeds = self._rng.integers(2**31, size=self.paired)
            return np.stack([dm_control_state(self.body.dm_task(random=np.random.RandomState(int(seeds[k]))),
                                              self._reset_physics(i)) for i, k in zip(systems, pair)])
        if self.reset_mode == "paper":
            return paper_states(self._qpos0[systems], self.layout, self._paper_adr, self._rng)
        task = self.body.dm_task(random=np.random.RandomState(int(self._rng.integers(2**31))))
        return np.stack([dm_control_state(task, self._reset_physics(i)) for i in systems])

    def _reset_physics(self, system: int):
        """A dm_control Physics of the system's model, on which its task's reset runs."""
        model = self.models[system]
        if id(model) not in self._dm_physics:
            from dm_control.mujoco import wrapper

            # A copy: dm_control flips the model's disable flags while resetting.
            self._dm_physics[id(model)] = self.body.dm_physics.from_model(wrapper.MjModel(copy.copy(model)))
        return self._dm_physics[id(model)]

    # ------------------------------------------------------------------ public extras
    @property
    def simulator(self):
        """The backend stepping the probed systems (``intersad.backends``)."""
        return self._sim

    def run_on(self, simulator) -> None:
        """Step the slots on ``simulator`` from now on: a ``BackendWindow`` of a population's shared backend."""
        self._sim = simulator

    def physics_state(self) -> np.ndarray:
        """``[B, nstate]`` FULLPHYSICS states (``mujoco.mj_getState`` layout) of the probed systems now."""
        return self._sim.physics_state()

    def shard_factories(self, k: int, num_probe: int | None = None) -> list[functools.partial]:
        """``k`` picklable constructors of FleetEnvs over disjoint contiguous subsets of the systems.

        For ``MultiSyncCollector`` workers. Shards report the systems' indices in this fleet and
        rebuild the same models (tolerance included); shard i is seeded with ``seed + 1 + i``.
        ``num_probe``: B of each shard (default: all its systems if this fleet probes all, else
        this fleet's B // k).
        """
        if not 1 <= k <= self.num_systems:
            raise ValueError(f"k={k} shards must be in [1, num_systems={self.num_systems}]")
        if self.reward_anomaly is not None:
            raise ValueError("shard_factories: a fleet with a reward_anomaly cannot be split "
                             "(its state covers all N systems)")
        if num_probe is None and self.num_probe < self.num_systems:
            num_probe = self.num_probe // k
            if num_probe == 0:
                raise ValueError(f"num_probe={self.num_probe} is smaller than k={k} shards")
        seed = self._config["seed"]
        factories = []
        for i, part in enumerate(np.array_split(np.arange(self.num_systems), k)):
            config = dict(self._config, num_probe=num_probe, seed=None if seed is None else seed + 1 + i,
                          labels=[self._config["labels"][j] for j in part])
            factories.append(functools.partial(FleetEnv, systems=[self.systems[j] for j in part],
                                               system_ids=self.system_ids[part].tolist(), **config))
        return factories


# ---------------------------------------------------------------------------- factory
def make_fleet(body: Body, num_systems: int = 1000, anomaly_ratio: float = 0.1, defect=None, *, seed: int = 0,
               **fleet_kwargs) -> FleetEnv:
    """A fleet of ``num_systems`` bodies, ``round(num_systems * anomaly_ratio)`` (half up) of them defective.

    The defective ones sit at seeded random positions (``intersad.systems_env.choose_anomalous``).
    ``defect`` is a ``Defect``, an edit, a list of edits, or a config's list of mappings
    ``{kind, field, names, value | add | scale}`` or mapping ``{name, mass, edits}``
    (``intersad.defect_edits.defect_from_config``); it is compiled on the body here even when no system
    carries it, so a bad one fails before anything trains. It is also what ``tolerance`` spreads.
    ``fleet_kwargs``: ``FleetEnv``'s settings (``num_probe``, ``horizon``, ``obs_noise``, ``mass``...).
    """
    body = as_body(body)
    defect = as_defect(defect)
    defective = choose_anomalous(num_systems, anomaly_ratio, seed)
    if defective.any() and defect is None:
        raise ValueError(f"body {body.name!r}: anomaly_ratio={anomaly_ratio} needs a defect (field 'defect')")
    mass = fleet_kwargs.get("mass", "density")
    if defect is not None and mass in MASS_MODES:
        # Compile it now even if no system carries it (a normal training fleet), so that a defect the
        # body cannot take is refused when the first fleet is built, not after training.
        build_system(body, defect, mass, _signature(compile_system(body, None, mass)))
    systems = [defect if d else None for d in defective.tolist()]
    return FleetEnv(body, systems, tolerance_of=defect, seed=seed, **fleet_kwargs)
