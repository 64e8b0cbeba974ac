"""The bodies InterSAD probes: dm_control's cheetah, walker, hopper, quadruped and ant, and any MJCF file.

The first four are the suite's own MJCF (visual-only assets stripped, a few frame sensors added so
that ``sensordata`` carries what the task reads) with the observation and reward of cheetah-run,
walker-walk, hopper-hop and quadruped-walk written in batch. They must equal dm_control's
``task.get_observation`` / ``task.get_reward`` (tests hold them to it), so the task constants are
dm_control's own.

ant is the paper's Ant: the MJCF dm_control ships for ``dm_control.locomotion.walkers.Ant``
(8 torque-driven hinges, leg capsules of radius .08), given a free root joint and a floor. There is
no suite task for it, so its reference is the small dm_control task ``AntForward`` below (state
observation, forward-velocity reward), which the batched functions must equal.

Control steps: the paper probed pybullet bodies with T = 10 actions of 0.0165 s (0.165 s), and how
much a probe reveals grows with the control step (thick cheetah, density-consistent mass, one shared
random sequence, iForest on 1000 cheetahs: ROC-AUC .50 at 0.01 s, .63-.73 at 0.02 s, .78 at 0.03 s,
.93 at 0.04 s, measured on this project's machine). Every body here defaults to a 0.02 s
control step (T = 10 covers 0.2 s, the nearest whole multiple of each body's physics step):
cheetah 2 x 0.01 s, walker 8 x 0.0025 s, hopper 4 x 0.005 s, quadruped 4 x 0.005 s, ant 10 x 0.002 s
(hopper's and quadruped's are also dm_control's own; dm_control's walker uses 0.025 s, its cheetah
0.01 s).
"""

from __future__ import annotations

import collections
import functools
import os

import dm_control
import mujoco
import numpy as np
from dm_control import mujoco as dm_mujoco
from dm_control.suite import base, cheetah, hopper, quadruped, walker
from dm_control.suite.utils import randomizers
from dm_control.utils.rewards import tolerance

from intersad.body_contract import Body, Readout, add_sensor, load_spec, strip_visual_assets

INF = float("inf")


# ---------------------------------------------------------------------------- cheetah-run
def _cheetah_spec() -> mujoco.MjSpec:
    return load_spec(*cheetah.get_model_and_assets())


def _cheetah_observation(r: Readout) -> np.ndarray:
    return np.concatenate([r.qpos[:, 1:], r.qvel], axis=1)


def _cheetah_reward(r: Readout) -> np.ndarray:
    speed = r.sensor("torso_subtreelinvel")[:, 0]
    return tolerance(speed, bounds=(cheetah._RUN_SPEED, INF), margin=cheetah._RUN_SPEED, value_at_margin=0,
                     sigmoid="linear")


CHEETAH = Body(
    name="cheetah",
    spec=_cheetah_spec,
    observation=_cheetah_observation,
    reward=_cheetah_reward,
    obs_dim=17,
    action_dim=6,
    frame_skip=2,
    dm_task=cheetah.Cheetah,
    dm_physics=cheetah.Physics,
)


# ---------------------------------------------------------------------------- walker-walk
_WALKER_BODIES = ("torso", "right_thigh", "right_leg", "right_foot", "left_thigh", "left_leg", "left_foot")


def _walker_spec() -> mujoco.MjSpec:
    spec = load_spec(*walker.get_model_and_assets())
    for name in _WALKER_BODIES:  # dm_control reads xmat[1:, ['xx', 'xz']]: every body but the world
        add_sensor(spec, "framexaxis", name)
        add_sensor(spec, "framezaxis", name)
    add_sensor(spec, "framepos", "torso")
    return spec


def _walker_observation(r: Readout) -> np.ndarray:
    n = r.state.shape[0]
    xx = r.sensors([f"intersad_framexaxis_xbody_{b}" for b in _WALKER_BODIES]).reshape(n, -1, 3)[:, :, 0]
    xz = r.sensors([f"intersad_framezaxis_xbody_{b}" for b in _WALKER_BODIES]).reshape(n, -1, 3)[:, :, 0]
    orientations = np.stack([xx, xz], axis=-1).reshape(n, -1)
    height = r.sensor("intersad_framepos_xbody_torso")[:, 2:3]
    return np.concatenate([orientations, height, r.qvel], axis=1)


def _walker_reward(r: Readout) -> np.ndarray:
    height = r.sensor("intersad_framepos_xbody_torso")[:, 2]
    upright = r.sensor("intersad_framezaxis_xbody_torso")[:, 2]
    speed = r.sensor("torso_subtreelinvel")[:, 0]
    standing = tolerance(height, bounds=(walker._STAND_HEIGHT, INF), margin=walker._STAND_HEIGHT / 2)
    stand_reward = (3 * standing + (1 + upright) / 2) / 4
    move_reward = tolerance(speed, bounds=(walker._WALK_SPEED, INF), margin=walker._WALK_SPEED / 2,
                            value_at_margin=0.5, sigmoid="linear")
    return stand_reward * (5 * move_reward + 1) / 6


WALKER = Body(
    name="walker",
    spec=_walker_spec,
    observation=_walker_observation,
    reward=_walker_reward,
    obs_dim=24,
    action_dim=6,
    frame_skip=8,
    dm_task=functools.partial(walker.PlanarWalker, move_speed=walker._WALK_SPEED),
    dm_physics=walker.Physics,
)


# ---------------------------------------------------------------------------- hopper-hop
def _hopper_spec() -> mujoco.MjSpec:
    spec = load_spec(*hopper.get_model_and_assets())
    add_sensor(spec, "framepos", "torso", objtype="body")  # dm_control's height() reads xipos
    add_sensor(spec, "framepos", "foot", objtype="body")
    return spec


def _hopper_observation(r: Readout) -> np.ndarray:
    touch = np.log1p(r.sensors(["touch_toe", "touch_heel"]))
    return np.concatenate([r.qpos[:, 1:], r.qvel, touch], axis=1)


def _hopper_reward(r: Readout) -> np.ndarray:
    height = r.sensor("intersad_framepos_body_torso")[:, 2] - r.sensor("intersad_framepos_body_foot")[:, 2]
    speed = r.sensor("torso_subtreelinvel")[:, 0]
    standing = tolerance(height, (hopper._STAND_HEIGHT, 2))
    hopping = tolerance(speed, bounds=(hopper._HOP_SPEED, INF), margin=hopper._HOP_SPEED / 2,
                        value_at_margin=0.5, sigmoid="linear")
    return standing * hopping


HOPPER = Body(
    name="hopper",
    spec=_hopper_spec,
    observation=_hopper_observation,
    reward=_hopper_reward,
    obs_dim=15,
    action_dim=4,
    frame_skip=4,
    dm_task=functools.partial(hopper.Hopper, hopping=True),
    dm_physics=hopper.Physics,
)


# ---------------------------------------------------------------------------- quadruped-walk
def _quadruped_spec() -> mujoco.MjSpec:
    xml = quadruped.make_model(floor_size=quadruped._DEFAULT_TIME_LIMIT * quadruped._WALK_SPEED)
    spec = load_spec(xml, dict(quadruped.common.ASSETS))
    add_sensor(spec, "framezaxis", "torso")
    return spec


def _quadruped_observation(r: Readout) -> np.ndarray:
    model = r.layout.model
    hinges = np.flatnonzero(model.jnt_type == mujoco.mjtJoint.mjJNT_HINGE)
    S = mujoco.mjtSensor
    return np.concatenate([
        r.qpos[:, model.jnt_qposadr[hinges]], r.qvel[:, model.jnt_dofadr[hinges]], r.act,  # egocentric_state
        r.sensor("velocimeter"),  # torso_velocity
        r.sensor("intersad_framezaxis_xbody_torso")[:, 2:3],  # torso_upright
        r.sensors(r.layout.sensor_names(S.mjSENS_GYRO, S.mjSENS_ACCELEROMETER)),  # imu
        np.arcsinh(r.sensors(r.layout.sensor_names(S.mjSENS_FORCE, S.mjSENS_TORQUE))),  # force_torque
    ], axis=1)


def _quadruped_reward(r: Readout) -> np.ndarray:
    speed = quadruped._WALK_SPEED
    move = tolerance(r.sensor("velocimeter")[:, 0], bounds=(speed, INF), margin=speed, value_at_margin=0.5,
                     sigmoid="linear")
    upright = tolerance(r.sensor("intersad_framezaxis_xbody_torso")[:, 2], bounds=(1.0, INF), sigmoid="linear",
                        margin=2.0, value_at_margin=0)  # quadruped._upright_reward with deviation_angle=0
    return upright * move


QUADRUPED = Body(
    name="quadruped",
    spec=_quadruped_spec,
    observation=_quadruped_observation,
    reward=_quadruped_reward,
    obs_dim=78,
    action_dim=12,
    frame_skip=4,
    dm_task=functools.partial(quadruped.Move, desired_speed=quadruped._WALK_SPEED),
    dm_physics=quadruped.Physics,
)


# ---------------------------------------------------------------------------- ant (the paper's Ant)
ANT_XML = os.path.join(os.path.dirname(dm_control.__file__), "third_party", "ant", "ant.xml")
_ANT_VELOCITY = "intersad_subtreelinvel_body_torso"
_ANT_MAX_LIFT_CM = 200


def _ant_spec() -> mujoco.MjSpec:
    """dm_control's Ant MJCF with what a standalone model lacks.

    The file is a walker meant to be attached to an arena: its torso has no joint and the world no
    floor. Added here: a free joint "root" on the torso (no damping, stiffness or armature, as MJCF's
    ``<freejoint/>``), an infinite plane "floor" under it (the file's geom defaults: friction 1,
    solref .02 1), and a subtreelinvel sensor on the torso for the reward. At the nominal pose
    (torso at z = .522) the four feet rest on the floor, 0.6 mm above it.

    Armature: the file gives every joint ``armature="1"``, a rotor inertia that outweighs the legs'
    own and hides a thicker leg from every probe (random probing at chance, ROC-AUC ~.58). pybullet's
    MJCF importer, which loaded the InterSAD paper's Ant, does not read ``armature``; it is set to 0
    here, as there (random probing then ~.81, the paper's RS-iForest .812).
    """
    with open(ANT_XML) as f:
        spec = load_spec(f.read())
    for joint in spec.joints:
        joint.armature = 0.0
    spec.body("torso").add_freejoint(name="root")
    spec.worldbody.add_geom(name="floor", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[0, 0, 0.05])
    add_sensor(spec, "subtreelinvel", "torso", objtype="body")
    return spec


def _ant_observation(r: Readout) -> np.ndarray:
    return np.concatenate([r.qpos[:, 2:], r.qvel], axis=1)


def _ant_reward(r: Readout) -> np.ndarray:
    return r.sensor(_ANT_VELOCITY)[:, 0]


class AntPhysics(dm_mujoco.Physics):
    """dm_control Physics of the ant."""

    def torso_velocity(self) -> np.ndarray:
        """Linear velocity of the ant's centre of mass in the world frame."""
        return self.named.data.sensordata[_ANT_VELOCITY].copy()


class AntForward(base.Task):
    """The paper's Ant task in dm_control: observe the state, be rewarded for moving forward.

    Observation: ``position`` (qpos without the root's x, y: torso height and orientation, then the 8
    joint angles) and ``velocity`` (qvel). Reward: the x velocity of the ant's centre of mass.
    ``initialize_episode`` draws every hinge uniformly in its range (the suite's randomizer, which
    also draws a root orientation, overwritten here), sets the torso upright above the origin and
    at the lowest height, in 1 cm steps from the floor up, where nothing touches (the suite
    quadruped's way of placing a body on the floor).
    """

    def initialize_episode(self, physics):
        randomizers.randomize_limited_and_rotational_joints(physics, self.random)
        root = physics.named.data.qpos["root"]
        root[3:] = 1.0, 0.0, 0.0, 0.0
        for step in range(_ANT_MAX_LIFT_CM + 1):  # quadruped._find_non_contacting_height resets the joints
            root[:3] = 0.0, 0.0, 0.01 * step
            physics.forward()
            if physics.data.ncon == 0:
                break
        else:
            raise RuntimeError(f"ant: no contact-free height below {_ANT_MAX_LIFT_CM} cm for qpos {physics.data.qpos}")
        super().initialize_episode(physics)

    def get_observation(self, physics):
        obs = collections.OrderedDict()
        obs["position"] = physics.data.qpos[2:].copy()
        obs["velocity"] = physics.velocity()
        return obs

    def get_reward(self, physics):
        return physics.torso_velocity()[0]


ANT = Body(
    name="ant",
    spec=_ant_spec,
    observation=_ant_observation,
    reward=_ant_reward,
    obs_dim=27,
    action_dim=8,
    frame_skip=10,
    dm_task=AntForward,
    dm_physics=AntPhysics,
)


# ---------------------------------------------------------------------------- any MJCF file
def _file_spec(path: str) -> mujoco.MjSpec:
    spec = mujoco.MjSpec.from_file(path)  # meshes and includes are read relative to the file
    strip_visual_assets(spec)
    return spec


def _joint_state_observation(sensors: tuple[str, ...], r: Readout) -> np.ndarray:
    return np.concatenate([r.qpos, r.qvel, *([r.sensors(sensors)] if sensors else [])], axis=1)


def _sensor_reward(sensor: str | None, r: Readout) -> np.ndarray:
    if sensor is None:
        return np.zeros(r.state.shape[0])
    return r.sensor(sensor)[:, 0]


@functools.lru_cache(maxsize=None)  # one Body per file and settings, so identical systems share one compiled model
def mjcf_body(path: str, *, sensors: tuple[str, ...] = (), reward_sensor: str | None = None, frame_skip: int = 1,
              name: str | None = None) -> Body:
    """A body from any MJCF file MuJoCo compiles, with a generic observation and reward.

    Observation: every joint position and velocity (``qpos``, ``qvel``), then the readings of the
    named ``sensors``. Reward: the first reading of ``reward_sensor`` (0 without one; InterSAD-T does
    not read rewards). Every actuator needs a ``ctrlrange`` (the action bounds). The "paper" reset
    perturbs every hinge and slide joint not attached to the world; there is no dm_control task, so
    the reference backend and ``reset="dm_control"`` are unavailable.
    """
    path = os.path.abspath(os.fspath(path))
    if not os.path.isfile(path):
        raise FileNotFoundError(f"body {path!r}: no such MJCF file")
    try:
        model = _file_spec(path).compile()
    except (ValueError, mujoco.FatalError) as e:
        raise ValueError(f"body {path!r}: MuJoCo cannot compile it: {e}") from None
    sensors = tuple(sensors)
    known = {mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_SENSOR, i) for i in range(model.nsensor)}
    unknown = [s for s in (*sensors, *([reward_sensor] if reward_sensor else [])) if s not in known]
    if unknown:
        raise ValueError(f"body {path!r}: no sensor named {unknown}; the file has {sorted(n for n in known if n)}")
    sensor_dim = sum(int(model.sensor_dim[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SENSOR, s)]) for s in sensors)
    return Body(
        name=name or os.path.splitext(os.path.basename(path))[0],
        spec=functools.partial(_file_spec, path),
        observation=functools.partial(_joint_state_observation, sensors),
        reward=functools.partial(_sensor_reward, reward_sensor),
        obs_dim=model.nq + model.nv + sensor_dim,
        action_dim=model.nu,
        frame_skip=frame_skip,
    )
