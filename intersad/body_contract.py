"""The ``Body`` contract: what a fleet needs to know about one kind of MuJoCo robot.

A body is an MJCF model (as an editable ``mujoco.MjSpec``) plus its task semantics written in
batch: an observation and a reward computed from the arrays that native stepping returns (state
and ``sensordata`` of n systems at once, wrapped in a ``Readout``), a control step, and the two
reset distributions a fleet can draw from ("paper" and "dm_control"). Concrete bodies live in
``components/bodies.py``; defects (how one system differs) in ``intersad/defect_edits.py``.

This module must not step physics, hold systems, or know about TorchRL.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Any, Callable

import mujoco
import numpy as np

FULLPHYSICS = int(mujoco.mjtState.mjSTATE_FULLPHYSICS)
RESETS = ("paper", "dm_control")
MASS_MODES = ("density", "settotalmass")


@dataclass(frozen=True, eq=False)
class Body:
    """One kind of robot a fleet is made of.

    Args:
        name: short name, used in error messages and registries.
        spec: returns a fresh ``MjSpec`` of the nominal body. It must already carry every sensor
            ``observation`` and ``reward`` read (see ``add_sensor``) and should not carry
            visual-only assets (see ``strip_visual_assets``): they cost compile time, not physics.
        observation: ``Readout -> [n, obs_dim]`` float array, the task's observation in batch.
        reward: ``Readout -> [n]`` float array, the task's reward in batch.
        obs_dim, action_dim: sizes of the observation and of the action (= ``model.nu``).
        frame_skip: physics steps per control step (the fleet may override it via a control
            timestep); the control step decides how much one probe reveals.
        paper_joints: joints the "paper" reset perturbs by U(-0.1, 0.1); ``None``: every hinge and
            slide joint that does not attach a body to the world.
        dm_task: ``random -> dm_control.suite.base.Task``, the dm_control task whose semantics
            ``observation`` and ``reward`` reproduce. Needed by the reference backend and by
            reset="dm_control" (which runs that task's own ``initialize_episode``).
        dm_physics: the ``dm_control.mujoco.Physics`` subclass ``dm_task`` reads.
    """

    name: str
    spec: Callable[[], mujoco.MjSpec]
    observation: Callable[["Readout"], np.ndarray]
    reward: Callable[["Readout"], np.ndarray]
    obs_dim: int
    action_dim: int
    frame_skip: int = 1
    paper_joints: tuple[str, ...] | None = None
    dm_task: Callable[..., Any] | None = None
    dm_physics: type | None = None

    def compile(self, defect=None, *, mass: str = "density",
                perturb: Callable[[mujoco.MjSpec], None] | None = None) -> mujoco.MjModel:
        """Compile one system: the nominal spec edited by ``defect`` (a ``Defect``), then by ``perturb``.

        ``mass="density"`` ignores the XML's ``<compiler settotalmass>`` so that a thicker limb is
        heavier (what the paper's pybullet loader did); ``"settotalmass"`` rescales the compiled
        masses to the XML's total, as MuJoCo's compiler would.
        """
        if mass not in MASS_MODES:
            raise ValueError(f"mass={mass!r} must be one of {MASS_MODES}")
        spec = _nominal_spec(self).copy()
        total = spec.compiler.settotalmass
        spec.compiler.settotalmass = -1  # deprecated in mujoco 4; applied below on the model instead
        if defect is not None:
            defect.apply(spec)
        if perturb is not None:
            perturb(spec)
        model = spec.compile()
        if mass == "settotalmass" and total > 0:
            mujoco.mj_setTotalmass(model, total)
            mujoco.mj_setConst(model, mujoco.MjData(model))
        return model


@functools.lru_cache(maxsize=None)
def as_body(body) -> Body:
    """``body`` itself, checked to be a ``Body`` (a name is resolved by ``components/registry.py``, not here)."""
    if not isinstance(body, Body):
        raise TypeError(f"body={body!r}: expected a Body (a shipped one's name resolves in components/registry.py)")
    return body


def _nominal_spec(body: Body) -> mujoco.MjSpec:
    # Parsing costs ~1 ms; a copy of the parsed spec ~0.1 ms.
    return body.spec()


# ---------------------------------------------------------------------------- spec helpers
def load_spec(xml: str | bytes, include: dict[str, bytes] | None = None) -> mujoco.MjSpec:
    """Parse MJCF (with its included files) into a spec stripped of visual-only assets."""
    if isinstance(xml, bytes):
        xml = xml.decode()
    spec = mujoco.MjSpec.from_string(xml, include=include)
    strip_visual_assets(spec)
    return spec


def strip_visual_assets(spec: mujoco.MjSpec) -> None:
    """Delete textures and unused height fields: dm_control's skybox alone costs ~45 of ~47 ms to compile."""
    for texture in list(spec.textures):
        spec.delete(texture)
    for material in spec.materials:
        material.textures = [""] * len(material.textures)
    used = {geom.hfieldname for geom in spec.geoms}
    for hfield in list(spec.hfields):
        if hfield.name not in used:
            spec.delete(hfield)


def add_sensor(spec: mujoco.MjSpec, kind: str, obj: str, objtype: str = "xbody", name: str | None = None) -> str:
    """Add a MuJoCo sensor (``kind`` as in MJCF: "framexaxis", "framezaxis", "framepos", ...) on ``obj``.

    ``objtype`` "xbody" is a body's frame (``xpos``/``xmat``), "body" its inertial frame
    (``xipos``/``ximat``). Returns the sensor's name.
    """
    name = name or f"intersad_{kind}_{objtype}_{obj}"
    spec.add_sensor(
        name=name,
        type=getattr(mujoco.mjtSensor, f"mjSENS_{kind.upper()}"),
        objtype=getattr(mujoco.mjtObj, f"mjOBJ_{objtype.upper()}"),
        objname=obj,
    )
    return name


# ---------------------------------------------------------------------------- batched readout
class Layout:
    """Where each quantity sits in a FULLPHYSICS state vector and in ``sensordata`` of one model."""

    def __init__(self, model: mujoco.MjModel):
        self.model = model
        self.nstate = mujoco.mj_stateSize(model, FULLPHYSICS)
        # mj_getState writes the components in the order of their bits: time, qpos, qvel, act, ...
        bits = mujoco.mjtState
        ends = np.cumsum([mujoco.mj_stateSize(model, int(b))
                          for b in (bits.mjSTATE_TIME, bits.mjSTATE_QPOS, bits.mjSTATE_QVEL, bits.mjSTATE_ACT)])
        self.time, self.qpos, self.qvel, self.act = (slice(int(a), int(b)) for a, b in zip([0, *ends[:-1]], ends))
        self.sensors = {
            mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_SENSOR, i):
                slice(model.sensor_adr[i], model.sensor_adr[i] + model.sensor_dim[i])
            for i in range(model.nsensor)
        }

    def sensor_names(self, *types: mujoco.mjtSensor) -> list[str]:
        """Names of the sensors of the given types, in model order (how dm_control lists them)."""
        wanted = {int(t) for t in types}
        return [mujoco.mj_id2name(self.model, mujoco.mjtObj.mjOBJ_SENSOR, i) for i in range(self.model.nsensor)
                if int(self.model.sensor_type[i]) in wanted]


class Readout:
    """State and sensordata of n systems at one instant: what ``Body.observation``/``reward`` read."""

    __slots__ = ("layout", "state", "sensordata")

    def __init__(self, layout: Layout, state: np.ndarray, sensordata: np.ndarray):
        self.layout, self.state, self.sensordata = layout, state, sensordata

    @property
    def qpos(self) -> np.ndarray:
        return self.state[:, self.layout.qpos]

    @property
    def qvel(self) -> np.ndarray:
        return self.state[:, self.layout.qvel]

    @property
    def act(self) -> np.ndarray:
        return self.state[:, self.layout.act]

    def sensor(self, name: str) -> np.ndarray:
        """``[n, dim]`` readings of the sensor ``name``."""
        try:
            return self.sensordata[:, self.layout.sensors[name]]
        except KeyError:
            raise KeyError(f"no sensor named {name!r}; the model has {sorted(self.layout.sensors)}") from None

    def sensors(self, names) -> np.ndarray:
        """Readings of several sensors side by side (as dm_control's ``named.data.sensordata[names]``)."""
        return np.concatenate([self.sensor(n) for n in names], axis=1)


# ---------------------------------------------------------------------------- reset distributions
def paper_joint_qpos(model: mujoco.MjModel, joints: tuple[str, ...] | None) -> np.ndarray:
    """qpos addresses the "paper" reset perturbs (see ``Body.paper_joints``)."""
    one_dof = (int(mujoco.mjtJoint.mjJNT_HINGE), int(mujoco.mjtJoint.mjJNT_SLIDE))
    if joints is None:
        ids = [j for j in range(model.njnt)
               if model.jnt_type[j] in one_dof and model.body_parentid[model.jnt_bodyid[j]] != 0]
    else:
        ids = []
        for name in joints:
            j = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, name)
            if j < 0 or model.jnt_type[j] not in one_dof:
                raise ValueError(f"paper_joints: {name!r} is not a hinge or slide joint of the model")
            ids.append(j)
    return model.jnt_qposadr[np.asarray(ids, dtype=int)]


def paper_states(qpos0: np.ndarray, layout: Layout, qpos_adr: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """The paper's reset: the given joints at nominal + U(-0.1, 0.1), zero velocity, time 0.

    ``qpos0`` is ``[n, nq]`` (each system's nominal pose); returns ``[n, nstate]`` states.
    """
    n = qpos0.shape[0]
    state = np.zeros((n, layout.nstate))
    qpos = qpos0.copy()
    qpos[:, qpos_adr] += rng.uniform(-0.1, 0.1, size=(n, qpos_adr.size))
    state[:, layout.qpos] = qpos
    return state


def dm_control_state(task, physics) -> np.ndarray:
    """dm_control's own reset: the suite ``task``'s ``initialize_episode`` (settling included) on ``physics``."""
    with physics.reset_context():
        task.initialize_episode(physics)
    return physics.get_state(sig=FULLPHYSICS)
