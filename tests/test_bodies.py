"""Bodies: the batched task semantics equal dm_control's own, the resets do what they say, a user body works."""

import mujoco
import numpy as np
import pytest
import torch
from dm_control import suite
from dm_control.mujoco import wrapper
from dm_control.rl import control
from dm_control.rl.control import flatten_observation
from scipy import stats
from torchrl.envs.utils import check_env_specs

from components import registry
from components.bodies import ANT, CHEETAH
from components.registry import BODIES
from intersad.body_contract import FULLPHYSICS, Body, Layout, Readout, dm_control_state, load_spec
from intersad.fleet import FleetEnv

SUITE_TASKS = {"cheetah": "run", "walker": "walk", "hopper": "hop", "quadruped": "walk"}


def _reference_env(name: str) -> control.Environment:
    """The dm_control environment a body's batched task must equal: the suite's, or the body's own task."""
    if name in SUITE_TASKS:
        return suite.load(name, SUITE_TASKS[name])
    body = BODIES[name]  # no suite task (ant): the body's dm_control task on its own MJCF
    physics = body.dm_physics.from_model(wrapper.MjModel(body.compile(mass="settotalmass")))
    return control.Environment(physics, body.dm_task(random=0))


def _visited_states(body: str) -> np.ndarray:
    """Physics states a fleet passes through under random actions, from both reset distributions."""
    states = []
    for reset in ("paper", "dm_control"):
        fleet = registry.make_fleet(body, num_systems=4, anomaly_ratio=0.0, reset=reset, mass="settotalmass", seed=3)
        td = fleet.reset()
        g = torch.Generator().manual_seed(0)
        for _ in range(fleet.horizon):
            td["action"] = torch.rand(fleet.action_spec.shape, generator=g) * 2 - 1
            td = fleet.step(td)["next"]
            states.append(fleet.physics_state())
    return np.concatenate(states)


def _readout_at(model: mujoco.MjModel, states: np.ndarray) -> Readout:
    """Sensordata at each state as dm_control computes it after setting a state (forward, actuation off)."""
    data = mujoco.MjData(model)
    model.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_ACTUATION
    sensordata = []
    for state in states:
        mujoco.mj_setState(model, data, state, FULLPHYSICS)
        mujoco.mj_forward(model, data)
        sensordata.append(data.sensordata.copy())
    model.opt.disableflags &= ~int(mujoco.mjtDisableBit.mjDSBL_ACTUATION)
    return Readout(Layout(model), states, np.stack(sensordata))


@pytest.mark.parametrize("name", sorted(BODIES))
def test_batched_task_equals_dm_control(name):
    body = BODIES[name]
    env = _reference_env(name)
    model = body.compile(mass="settotalmass")  # the suite's cheetah keeps its total mass
    np.testing.assert_allclose(model.body_mass, env.physics.model.body_mass, rtol=1e-12)
    states = _visited_states(name)
    readout = _readout_at(model, states)
    obs, reward = body.observation(readout), body.reward(readout)
    assert obs.shape == (len(states), body.obs_dim) and reward.shape == (len(states),)
    for i, state in enumerate(states):
        with env.physics.reset_context():
            env.physics.set_state(state, sig=FULLPHYSICS)
        expected = flatten_observation(env.task.get_observation(env.physics))["observations"]
        np.testing.assert_allclose(obs[i], expected, atol=1e-10, rtol=0)
        np.testing.assert_allclose(reward[i], env.task.get_reward(env.physics), atol=1e-10, rtol=0)
    if name == "hopper":  # the states exercised the touch sensors
        assert (obs[:, -2:] > 0).any()
    assert np.ptp(reward) > 0 or name == "cheetah"


def test_ant_is_dm_controls_ant_on_a_floor():
    """The MJCF of dm_control.locomotion.walkers.Ant, given a free root, a floor and a velocity sensor."""
    from dm_control.locomotion.walkers import Ant

    model = ANT.compile()
    walker = wrapper.MjModel.from_xml_string(Ant().mjcf_model.to_xml_string(), assets=Ant().mjcf_model.get_assets())
    assert model.nu == walker.nu == 8 and model.opt.timestep == walker.opt.timestep == 0.002
    hinges = model.jnt_type == mujoco.mjtJoint.mjJNT_HINGE
    assert hinges.sum() == 8 and model.jnt_type[0] == mujoco.mjtJoint.mjJNT_FREE and model.nq == 15 and model.nv == 14
    np.testing.assert_array_equal(model.actuator_gear[:, 0], 75)
    np.testing.assert_array_equal(model.actuator_ctrlrange, [[-1, 1]] * 8)
    floor = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "floor")
    assert model.geom_type[floor] == mujoco.mjtGeom.mjGEOM_PLANE
    assert model.dof_damping[:6].sum() == 0 and model.dof_armature.sum() == 0 and model.jnt_stiffness[0] == 0
    # standing at nominal: the feet touch the floor, the ant rests on them for 1 s of zero action
    # (without armature it sinks on its legs' springs, its torso, radius .25, stays off the floor)
    fleet = registry.make_fleet("ant", num_systems=2, anomaly_ratio=0.0, horizon=50, seed=0)
    assert fleet.control_timestep == pytest.approx(0.02)
    td = fleet.reset()
    for _ in range(50):
        td["action"] = torch.zeros(2, 8)
        td = fleet.step(td)["next"]
    height = fleet.physics_state()[:, fleet.layout.qpos][:, 2]
    assert ((height > 0.27) & (height < 0.6)).all()


def test_ant_dm_control_reset_draws_joints_and_clears_the_floor():
    physics = ANT.dm_physics.from_model(wrapper.MjModel(ANT.compile()))
    task = ANT.dm_task(random=np.random.RandomState(0))
    qpos = [dm_control_state(task, physics)[1:16] for _ in range(5)]
    for q in qpos:
        np.testing.assert_array_equal(q[[0, 1, 3, 4, 5, 6]], [0, 0, 1, 0, 0, 0])  # upright above the origin
        with physics.reset_context():
            physics.data.qpos[:] = q
        assert physics.data.ncon == 0
        with physics.reset_context():
            physics.data.qpos[:] = q - np.eye(15)[2] * 0.01  # 1 cm lower it would touch
        assert physics.data.ncon > 0
    assert np.std([q[7:] for q in qpos]) > 0.1


def test_visual_assets_stripped():
    model = CHEETAH.compile()  # the skybox texture alone costs ~45 of ~47 ms of a compile
    assert model.ntex == 0 and model.nhfield == 0 and model.nsensor == 1


def test_paper_reset_is_joint_noise_around_nominal():
    n = 300
    fleet = registry.make_fleet("cheetah", num_systems=n, anomaly_ratio=0.0, seed=1)
    draws = []
    for _ in range(2):
        fleet.reset()
        state, layout = fleet.physics_state(), fleet.layout
        qpos, qvel = state[:, layout.qpos], state[:, layout.qvel]
        nominal = fleet.models[0].qpos0
        np.testing.assert_array_equal(qpos[:, :3], np.broadcast_to(nominal[:3], (n, 3)))  # root untouched
        assert (qvel == 0).all() and (state[:, layout.time] == 0).all()
        draws.append(qpos[:, 3:] - nominal[3:])
    for noise in draws:
        assert np.abs(noise).max() <= 0.1
        # per joint, across the systems: U(-0.1, 0.1), each system its own draw (a perturbation
        # shared by all systems would have no spread across them and would not average out)
        for column in noise.T:
            assert stats.kstest(column, "uniform", args=(-0.1, 0.2)).pvalue > 1e-3
            assert abs(column.mean()) < 4 * 0.2 / np.sqrt(12 * n)
        # the joints of one system are drawn independently of each other
        corr = np.corrcoef(noise.T)
        assert np.abs(corr[np.triu_indices(6, 1)]).max() < 0.2
    # a new reset draws anew
    assert abs(np.corrcoef(draws[0].ravel(), draws[1].ravel())[0, 1]) < 0.06


def test_dm_control_reset_is_the_suite_tasks_own():
    env = suite.load("cheetah", "run", task_kwargs={"random": 7})
    env.reset()
    physics = CHEETAH.dm_physics.from_model(wrapper.MjModel(CHEETAH.compile(mass="settotalmass")))
    ours = dm_control_state(CHEETAH.dm_task(random=np.random.RandomState(7)), physics)
    np.testing.assert_allclose(ours, env.physics.get_state(sig=FULLPHYSICS), atol=1e-12)


# A body of the user's own MJCF: a cart-pole, observed by position and velocity, rewarded for uprightness.
_CARTPOLE = """
<mujoco model="cartpole">
  <option timestep="0.01"/>
  <worldbody>
    <geom name="floor" type="plane" size="3 3 .1"/>
    <body name="cart" pos="0 0 1">
      <joint name="slider" type="slide" axis="1 0 0" limited="true" range="-2 2"/>
      <geom name="cart" type="box" size=".2 .1 .05" mass="1"/>
      <body name="pole">
        <joint name="hinge" type="hinge" axis="0 1 0"/>
        <geom name="pole" type="capsule" fromto="0 0 0 0 0 .6" size=".03"/>
      </body>
    </body>
  </worldbody>
  <actuator><motor name="push" joint="slider" gear="10" ctrllimited="true" ctrlrange="-1 1"/></actuator>
</mujoco>
"""


def _cartpole_spec():
    spec = load_spec(_CARTPOLE)
    spec.add_sensor(name="pole_up", type=mujoco.mjtSensor.mjSENS_FRAMEZAXIS, objtype=mujoco.mjtObj.mjOBJ_XBODY,
                    objname="pole")
    return spec


CARTPOLE = Body(
    name="cartpole",
    spec=_cartpole_spec,
    observation=lambda r: np.concatenate([r.qpos, r.qvel], axis=1),
    reward=lambda r: r.sensor("pole_up")[:, 2],
    obs_dim=4,
    action_dim=1,
    frame_skip=2,
    paper_joints=("hinge",),
)


def test_user_body_in_a_fleet():
    from intersad.defect_edits import geom_length

    fleet = FleetEnv(CARTPOLE, [None, None, geom_length("pole", scale=1.5)], horizon=5, seed=0)
    check_env_specs(fleet)
    rollout = fleet.rollout(5)
    assert rollout.shape == (3, 5) and rollout["next", "reward"].shape == (3, 5, 1)
    assert fleet.labels.tolist() == [False, False, True]
    assert fleet.models[0].geom_size[2, 1] == pytest.approx(0.3)
    assert fleet.models[2].geom_size[2, 1] == pytest.approx(0.45)
    with pytest.raises(ValueError, match="dm_task"):
        FleetEnv(CARTPOLE, [None], backend="reference")


def test_a_body_the_fleet_cannot_run_is_refused_when_built():
    """Each mismatch between a Body's declaration and its model is a ValueError at construction."""
    import dataclasses

    # reset="dm_control" and the reference backend need both the task and the physics class
    for body in (CARTPOLE, dataclasses.replace(CARTPOLE, dm_task=CHEETAH.dm_task),
                 dataclasses.replace(CARTPOLE, dm_physics=CHEETAH.dm_physics)):
        for kwargs in (dict(reset="dm_control"), dict(backend="reference")):
            with pytest.raises(ValueError, match="dm_task/dm_physics"):
                FleetEnv(body, [None], **kwargs)
    with pytest.raises(ValueError, match="action_dim"):
        FleetEnv(dataclasses.replace(CARTPOLE, action_dim=2), [None])
    unlimited = _CARTPOLE.replace('ctrllimited="true" ctrlrange="-1 1"', 'ctrllimited="false"')
    with pytest.raises(ValueError, match="ctrlrange"):
        FleetEnv(dataclasses.replace(CARTPOLE, spec=lambda: load_spec(unlimited)), [None])
    with pytest.raises(ValueError, match="observation has shape"):
        FleetEnv(dataclasses.replace(CARTPOLE, obs_dim=5), [None])
    with pytest.raises(ValueError, match="observation has shape"):
        FleetEnv(dataclasses.replace(CARTPOLE, reward=lambda r: r.qpos), [None])


# A ball on a slide joint above the floor. Its arena is too small for the contact solver: MuJoCo raises
# ("mj_stackAlloc: out of memory") when the ball touches the floor, which the thick one does on step 3.
_BALL = """
<mujoco model="ball">
  <size memory="3K"/>
  <option timestep="0.01"/>
  <worldbody>
    <geom name="floor" type="plane" size="3 3 .1"/>
    <body name="ball" pos="0 0 1">
      <joint name="lift" type="slide" axis="0 0 1"/>
      <geom name="ball" type="sphere" size=".1" mass="1" condim="6"/>
    </body>
  </worldbody>
  <actuator><motor name="push" joint="lift" ctrllimited="true" ctrlrange="-1 1"/></actuator>
</mujoco>
"""
BALL = Body(name="ball", spec=lambda: load_spec(_BALL), observation=lambda r: np.concatenate([r.qpos, r.qvel], axis=1),
            reward=lambda r: r.qpos[:, 0], obs_dim=2, action_dim=1, frame_skip=2)


def test_a_system_mujoco_raises_on_is_frozen_and_flagged_while_the_rest_goes_on():
    from intersad.defect_edits import geom_radius

    fleet = FleetEnv(BALL, [None, geom_radius("ball", value=0.99), None], horizon=5, seed=0)
    td = fleet.reset()
    unstable, obs, states = [], [], []
    for _ in range(5):
        td = fleet.step(td.set("action", torch.zeros(3, 1)))["next"]
        unstable.append(td["system", "unstable"].tolist())
        obs.append(td["observation"])
        states.append(fleet.physics_state())
    assert unstable[1] == [False, False, False] and all(u == [False, True, False] for u in unstable[2:])
    assert all(torch.equal(o[1], obs[1][1]) for o in obs[2:])  # frozen at its last state
    assert all((s[1] == states[1][1]).all() for s in states[2:])
    assert (torch.diff(torch.stack(obs)[:, [0, 2], 0], dim=0) < 0).all()  # the others keep falling


def test_a_system_mujoco_cannot_start_is_flagged_at_its_first_step_while_the_rest_goes_on():
    """A ball that starts in contact (radius past its height) makes MuJoCo raise at reset itself."""
    from intersad.defect_edits import geom_radius

    fleet = FleetEnv(BALL, [None, geom_radius("ball", value=1.02), None], horizon=3, seed=0)
    td = fleet.reset()
    assert torch.isfinite(td["observation"]).all()
    for _ in range(3):
        td = fleet.step(td.set("action", torch.zeros(3, 1)))["next"]
        assert td["system", "unstable"].tolist() == [False, True, False]
    assert (td["observation"][[0, 2], 0] < 1.0).all()  # the others fell
