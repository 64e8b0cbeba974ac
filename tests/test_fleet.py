"""FleetEnv: fast and reference backends agree, specs, seeding, collectors, sharding, bad input, instability."""

import gc
import os
import pickle
import sys

import mujoco
import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import stats
from torchrl.collectors import Collector, MultiSyncCollector
from torchrl.data import Categorical
from torchrl.envs.utils import check_env_specs

from components import registry
from components.bodies import CHEETAH
from components.defects import THICK_CHEETAH
from components.registry import BODIES
from intersad import keys
from intersad.defect_edits import Defect, DefectError, actuator_gear, geom_radius
from intersad.fleet import FleetEnv, make_fleet
from intersad.reward_anomalies import RewardBias
from intersad.systems_env import SystemsEnv, choose_anomalous


def _random_actions(fleet, steps, seed=0):
    g = torch.Generator().manual_seed(seed)
    low, high = fleet.action_spec.space.low, fleet.action_spec.space.high
    return low + (high - low) * torch.rand(steps, *low.shape, generator=g)


def _probe(fleet, actions):
    """Observations and rewards of a closed-loop run under the given actions (auto-reset every T steps)."""
    td = fleet.reset()
    obs, rewards, index = [td[keys.OBS]], [], [td[keys.SYSTEM_INDEX]]
    for a in actions:
        if td[keys.DONE].any():
            td = fleet.reset()
            obs.append(td[keys.OBS])
        td[keys.ACTION] = a
        td = fleet.step(td)["next"]
        obs.append(td[keys.OBS])
        rewards.append(td[keys.REWARD])
        index.append(td[keys.SYSTEM_INDEX])
    return torch.stack(obs), torch.stack(rewards), torch.stack(index)


@pytest.mark.parametrize("body", sorted(BODIES))
def test_fast_equals_reference(body):
    kwargs = dict(num_systems=6, anomaly_ratio=0.5, num_probe=4, horizon=4, seed=2)
    fast, reference = registry.make_fleet(body, **kwargs), registry.make_fleet(body, backend="reference", **kwargs)
    actions = _random_actions(fast, 8)
    obs_f, rew_f, idx_f = _probe(fast, actions)
    obs_r, rew_r, idx_r = _probe(reference, actions)
    assert torch.equal(idx_f, idx_r)
    assert obs_f.std() > 0.05 and rew_f.shape == (8, 4, 1)
    # relative: cheetah's and hopper's rewards are ~1e-3, an absolute 1e-5 would pass a 1% error
    torch.testing.assert_close(obs_f, obs_r, rtol=1e-6, atol=1e-10)
    torch.testing.assert_close(rew_f, rew_r, rtol=1e-6, atol=1e-10)
    # the same MuJoCo calls in the same order as dm_control (warm start included): equal to rounding
    np.testing.assert_allclose(fast.physics_state(), reference.physics_state(), atol=1e-14, rtol=0)


def test_fast_equals_reference_dm_control_reset_and_other_control_step():
    kwargs = dict(num_systems=3, anomaly_ratio=0.34, reset="dm_control", control_timestep=0.03, horizon=3, seed=5)
    fast = registry.make_fleet("cheetah", **kwargs)
    reference = registry.make_fleet("cheetah", backend="reference", **kwargs)
    assert fast.n_sub_steps == 3 and fast.control_timestep == pytest.approx(0.03)
    actions = _random_actions(fast, 3)
    obs_f, rew_f, _ = _probe(fast, actions)
    obs_r, rew_r, _ = _probe(reference, actions)
    torch.testing.assert_close(obs_f, obs_r, rtol=1e-6, atol=1e-10)
    torch.testing.assert_close(rew_f, rew_r, rtol=1e-6, atol=1e-10)


@pytest.mark.parametrize("backend", ["fast", "reference"])
def test_check_env_specs(backend):
    check_env_specs(registry.make_fleet("walker", num_systems=4, num_probe=3, obs_noise=0.05, backend=backend))


def test_labels_count_and_seeded_placement():
    fleet = registry.make_fleet("cheetah", num_systems=1000, anomaly_ratio=0.1, seed=3)
    labels = fleet.labels
    assert labels.sum() == 100 and not labels[:100].all()
    assert torch.equal(labels, registry.make_fleet("cheetah", num_systems=1000, seed=3).labels)
    assert not torch.equal(labels, registry.make_fleet("cheetah", num_systems=1000, seed=4).labels)
    assert registry.make_fleet("cheetah", num_systems=15, anomaly_ratio=0.1).labels.sum() == 2  # 1.5, half up
    assert len({id(m) for m in fleet.models}) == 2  # one compiled model per distinct variant
    td = fleet.reset()
    assert torch.equal(td[keys.LABEL], labels[td[keys.SYSTEM_INDEX]])


def test_seeding_reproducible_and_rng_state_replays():
    kwargs = dict(num_systems=10, num_probe=4, horizon=3, obs_noise=0.05)
    a, b, c = (registry.make_fleet("hopper", seed=s, **kwargs) for s in (1, 1, 2))
    actions = _random_actions(a, 6)
    run_a, run_b, run_c = _probe(a, actions), _probe(b, actions), _probe(c, actions)
    for x, y in zip(run_a, run_b):
        assert torch.equal(x, y)
    assert not torch.equal(run_a[0], run_c[0])
    a.set_seed(7), b.set_seed(8)
    assert not torch.equal(a.reset()[keys.OBS], b.reset()[keys.OBS])
    state = a.rng_state()  # what a checkpoint saves: resuming replays the same draws
    first = a.reset()[keys.OBS]
    a.set_rng_state(state)
    assert torch.equal(a.reset()[keys.OBS], first)



def _first_states(body, seed, **kwargs):
    """Physics states and observations right after the first reset of a fresh fleet."""
    fleet = registry.make_fleet(body, seed=seed, **kwargs)
    td = fleet.reset()
    return fleet, fleet.physics_state(), td[keys.OBS]


@settings(max_examples=25)
@given(body=st.sampled_from(["cheetah", "hopper", "walker"]), num_systems=st.integers(2, 12),
       data=st.data(), seed=st.integers(0, 2**16), other=st.integers(1, 2**16))
def test_initial_states_and_noise_are_drawn_per_system_from_the_seed(body, num_systems, data, seed, other):
    """Every probed system gets its own reset perturbation and its own noise, and both come from the seed."""
    kwargs = dict(num_systems=num_systems, anomaly_ratio=0.25, horizon=2,
                  num_probe=data.draw(st.integers(2, num_systems), label="num_probe"))
    fleet, state, obs = _first_states(body, seed, **kwargs)
    adr = fleet._paper_adr
    nominal = fleet._qpos0[fleet.system_index.numpy()][:, adr]
    perturbation = state[:, fleet.layout.qpos][:, adr] - nominal
    # the "paper" reset: each system, each joint its own draw
    assert all(np.unique(column).size == column.size for column in perturbation.T), perturbation
    # the same seed replays it, on a new fleet and after set_seed; another seed moves every system
    _, again, again_obs = _first_states(body, seed, **kwargs)
    np.testing.assert_array_equal(again, state)
    assert torch.equal(again_obs, obs)
    fleet.set_seed(seed)
    fleet.reset()
    np.testing.assert_array_equal(fleet.physics_state(), state)
    _, moved, _ = _first_states(body, seed + other, **kwargs)
    assert (moved[:, fleet.layout.qpos][:, adr] != state[:, fleet.layout.qpos][:, adr]).all()
    # observation noise: on the reset observation and on a step's, a value of its own per system and coordinate
    noisy = registry.make_fleet(body, seed=seed, obs_noise=0.1, **kwargs)
    noises = [noisy.reset()[keys.OBS] - obs]
    action = torch.zeros(noisy.action_spec.shape)
    fleet.set_seed(seed), noisy.set_seed(seed)  # the same systems from the same states, with and without noise
    clean_next = fleet.step(fleet.reset().set(keys.ACTION, action))["next", keys.OBS]
    noises.append(noisy.step(noisy.reset().set(keys.ACTION, action))["next", keys.OBS] - clean_next)
    for noise in noises:
        assert (noise != 0).all()
        assert all(torch.unique(column).numel() == column.numel() for column in noise.T)
        assert all(torch.unique(row).numel() == row.numel() for row in noise)


def test_observation_noise_is_gaussian_per_system_coordinate_and_step():
    """sigma * N(0, 1), independent across systems, coordinates and steps, reset observations included."""
    sigma, n = 0.05, 300
    kwargs = dict(num_systems=n, anomaly_ratio=0.0, horizon=3, seed=1)
    noisy, clean = registry.make_fleet("cheetah", obs_noise=sigma, **kwargs), registry.make_fleet("cheetah", **kwargs)
    actions = _random_actions(clean, 3)
    z = (_probe(noisy, actions)[0] - _probe(clean, actions)[0]) / sigma  # [reset + 3 steps, N, 17]
    assert z.shape == (4, n, 17)
    # per step and coordinate, across the systems: unit spread (a vector shared by all systems has none)
    spread = z.std(dim=1)
    assert ((spread > 0.8) & (spread < 1.2)).all(), spread
    # and zero mean to within 4 standard errors (a draw shared by all systems would not average out)
    assert (z.mean(dim=1).abs() < 4 / n**0.5).all()
    # per system, across its coordinates and steps: unit spread too (one scalar per system would have none)
    per_system = z.permute(1, 0, 2).reshape(n, -1).std(dim=1)
    assert ((per_system > 0.6) & (per_system < 1.4)).all(), per_system
    # a fresh draw every step: successive noises of a system are uncorrelated
    for t in range(3):
        r = np.corrcoef(z[t].flatten().numpy(), z[t + 1].flatten().numpy())[0, 1]
        assert abs(r) < 0.06, (t, r)
    assert stats.kstest(z.flatten().numpy(), "norm").pvalue > 1e-3

def test_collector_gives_b_by_t_batches():
    fleet = registry.make_fleet("cheetah", num_systems=8, num_probe=4, horizon=5, seed=0)
    collector = Collector(fleet, policy=None, frames_per_batch=20, total_frames=40)
    batches = list(collector)
    collector.shutdown()
    assert len(batches) == 2
    for batch in batches:
        assert batch.shape == (4, 5)
        assert batch["next", keys.TRUNCATED][:, -1].all()
        index = batch[keys.SYSTEM_INDEX]
        assert (index == index[:, :1]).all()  # a row is one system for its whole probe
        assert torch.equal(batch[keys.LABEL], fleet.labels[index])


@pytest.mark.slow
def test_multisync_collector_over_shards():
    fleet = registry.make_fleet("cheetah", num_systems=8, anomaly_ratio=0.25, horizon=4, tolerance=0.01, seed=0,
                                nthread=1)
    factories = fleet.shard_factories(2)
    shards = [pickle.loads(pickle.dumps(f))() for f in factories]  # workers may be spawned
    assert [s.system_ids.tolist() for s in shards] == [[0, 1, 2, 3], [4, 5, 6, 7]]
    # the tolerance spread of system 6 is rebuilt by its shard
    np.testing.assert_array_equal(shards[1].models[2].geom_size, fleet.models[6].geom_size)
    assert torch.equal(torch.cat([s.labels for s in shards]), fleet.labels)
    collector = MultiSyncCollector(factories, policy=None, frames_per_batch=32, total_frames=64, cat_results="stack")
    seen = set()
    for batch in collector:
        assert batch[keys.OBS].shape[-1] == 17 and batch.shape[-1] == 4
        index = batch[keys.SYSTEM_INDEX].reshape(-1)
        assert torch.equal(batch[keys.LABEL].reshape(-1), fleet.labels[index])
        seen |= set(index.tolist())
    collector.shutdown()
    assert seen == set(range(8))


def test_bad_input_is_refused():
    fleet = registry.make_fleet("cheetah", num_systems=4, num_probe=2, seed=0)
    td = fleet.reset()
    bad = torch.zeros(2, 6)
    bad[1, 3] = float("nan")
    td[keys.ACTION] = bad
    system = td[keys.SYSTEM_INDEX][1].item()
    with pytest.raises(ValueError, match=rf"non-finite action for systems \[{system}\] \(field 'action'\)"):
        fleet.step(td)
    td[keys.ACTION] = torch.zeros(2, 5)
    with pytest.raises(ValueError, match=r"action has shape \(2, 5\), expected \(2, 6\)"):
        fleet.step(td)
    with pytest.raises(ValueError, match="unknown body 'octopus'.*field 'body'"):
        registry.make_fleet("octopus")
    with pytest.raises(TypeError, match="body='cheetah': expected a Body"):  # the framework takes objects only
        make_fleet("cheetah")
    with pytest.raises(ValueError, match="unknown defect 'wobbly'.*field 'defect'"):
        registry.make_fleet("cheetah", defect="wobbly")
    with pytest.raises(ValueError, match=r"control_timestep=0.015.*integer multiple"):
        registry.make_fleet("cheetah", num_systems=2, control_timestep=0.015)
    for kwargs in (dict(reset="gym"), dict(backend="gpu"), dict(mass="heavy"), dict(tolerance=-0.1)):
        with pytest.raises(ValueError, match=next(iter(kwargs))):
            registry.make_fleet("cheetah", num_systems=2, **kwargs)


@pytest.mark.parametrize("backend", ["fast", "reference"])
def test_unstable_system_is_frozen_and_flagged_while_the_rest_goes_on(backend):
    rocket = Defect(actuator_gear(["bthigh", "bshin"], value=1e12), name="rocket")
    fleet = FleetEnv(CHEETAH, [None, rocket, None], backend=backend, seed=0)
    healthy = FleetEnv(CHEETAH, [None, None, None], backend=backend, seed=0)
    actions = torch.full((4, 3, 6), 0.5)
    td, ref = fleet.reset(), healthy.reset()
    frozen = []
    for a in actions:
        td[keys.ACTION], ref[keys.ACTION] = a, a
        td, ref = fleet.step(td)["next"], healthy.step(ref)["next"]
        assert td[keys.UNSTABLE].tolist() == [False, True, False]
        assert torch.isfinite(td[keys.OBS]).all() and torch.isfinite(td[keys.REWARD]).all()
        assert torch.equal(td[keys.OBS][[0, 2]], ref[keys.OBS][[0, 2]])
        frozen.append(td[keys.OBS][1])
    assert all(torch.equal(frozen[0], f) for f in frozen)
    assert not fleet.reset()[keys.UNSTABLE].any()  # a new probe starts clean


def test_fast_backend_does_not_depend_on_thread_count():
    """Each slot keeps its own MjData (warm start included), so threads only split the work."""
    kwargs = dict(num_systems=12, anomaly_ratio=0.25, num_probe=6, horizon=3, seed=4)
    states = []
    for nthread in (1, 3):
        fleet = registry.make_fleet("hopper", nthread=nthread, **kwargs)
        _probe(fleet, _random_actions(fleet, 7))
        states.append(fleet.physics_state())
    np.testing.assert_array_equal(states[0], states[1])


# ---------------------------------------------------------------------------- SystemsEnv contract
class _Toy(SystemsEnv):
    """A SystemsEnv of the base class's defaults: system i's clean state is [i, steps since its reset]."""

    def __init__(self, labels=(False, True, False, True, False), **kwargs):
        self.seeds = []  # what _seed_systems received
        super().__init__(labels=torch.as_tensor(labels), obs_dim=2, action_dim=1, **kwargs)
        self.state = torch.zeros(self.num_probe, 2)

    def _seed_systems(self, seed):
        self.seeds.append(seed)

    def _reset_systems(self, system_index, slots):
        self.state[slots] = torch.stack([system_index.float(), torch.zeros(len(slots))], 1)
        return self.state[slots]

    def _step_systems(self, action):
        self.state[:, 1] += 1
        return self.state.clone(), self.state[:, 0].clone(), torch.zeros(self.num_probe, dtype=torch.bool)


def _draws(env, resets=4):
    """The systems each of a few successive resets puts in the slots."""
    return [env.reset()[keys.SYSTEM_INDEX].tolist() for _ in range(resets)]


def test_choose_anomalous_takes_every_ratio_from_none_to_all_and_refuses_beyond():
    assert not choose_anomalous(7, 0.0).any() and choose_anomalous(7, 1.0).all()
    assert choose_anomalous(1, 0.5).sum() == 1 and choose_anomalous(3, 0.5, seed=1).sum() == 2  # half up
    for ratio in (-1e-9, 1.0 + 1e-9):
        with pytest.raises(ValueError, match="ratio"):
            choose_anomalous(7, ratio)
    with pytest.raises(ValueError, match="num_systems"):
        choose_anomalous(0, 0.5)
    assert choose_anomalous(1, 0.0).shape == (1,)
    assert torch.equal(choose_anomalous(50, 0.2), choose_anomalous(50, 0.2, seed=0))  # the default seed is 0


def test_slot_state_is_shared_only_in_tensors_of_its_own_shape_and_dtype():
    fleet = registry.make_fleet("cheetah", num_systems=6, num_probe=3)
    slots, steps, unstable = fleet.slot_state
    for name, bad in (("slots", (slots[:2], steps, unstable)), ("steps", (slots, steps.float(), unstable)),
                      ("unstable", (slots, steps, unstable.long()[:2]))):  # a shape, a dtype, both
        with pytest.raises(ValueError, match=f"share_slot_state: {name} is"):
            fleet.share_slot_state(*bad)
    mine = (slots.clone(), steps.clone(), unstable.clone())
    fleet.share_slot_state(*mine)
    assert all(a is b for a, b in zip(fleet.slot_state, mine))


def test_systems_env_defaults_are_the_documented_ones():
    """Actions in [-1, 1], T = 10, no noise, seed 0 (the subclass's randomness seeded too)."""
    env, explicit = _Toy(num_probe=2), _Toy(num_probe=2, action_low=-1.0, action_high=1.0, horizon=10,
                                             obs_noise=0.0, seed=0)
    for e in (env, explicit):
        assert torch.equal(e.action_spec.space.low, torch.full((2, 1), -1.0))
        assert torch.equal(e.action_spec.space.high, torch.full((2, 1), 1.0))
    assert env.horizon == 10 and env.obs_noise == 0.0 and env.seeds == [0]
    assert _draws(env) == _draws(explicit)
    td = env.reset()
    assert torch.equal(td[keys.OBS], env.state)  # noise-free: the clean state itself
    for t in range(1, 11):
        td = env.step(td.set(keys.ACTION, torch.zeros(2, 1)))["next"]
        assert td[keys.TRUNCATED].all() == (t == 10) and td[keys.DONE].all() == (t == 10)
        assert torch.equal(td[keys.OBS], env.state)


def test_systems_env_seed_seeds_the_slots_and_the_subclass():
    seeded, unseeded = _Toy(num_probe=2, seed=7), _Toy(num_probe=2, seed=None)
    assert seeded.seeds == [7]
    unseeded.set_seed(7)
    assert unseeded.seeds == [7] and _draws(seeded) == _draws(unseeded)
    # None seeds deterministically, as 0: in the constructor and in set_seed
    assert _draws(_Toy(num_probe=2, seed=None)) == _draws(_Toy(num_probe=2, seed=0))
    env = _Toy(num_probe=2, seed=3)
    env.set_seed(None)
    assert env.seeds == [3, 0] and _draws(env) == _draws(_Toy(num_probe=2, seed=0))


def test_systems_env_validation_boundaries():
    """The extreme valid values are accepted; the first invalid ones are refused, naming the field."""
    assert _Toy(labels=[True]).num_systems == 1  # one system is a fleet
    for n in (1, 5):
        assert _Toy(num_probe=n).batch_size == (n,)
    for n in (0, 6):
        with pytest.raises(ValueError, match="num_probe"):
            _Toy(num_probe=n)
    env = _Toy(horizon=1)
    td = env.step(env.reset().set(keys.ACTION, torch.zeros(5, 1)))["next"]
    assert td[keys.TRUNCATED].all()
    with pytest.raises(ValueError, match="horizon"):
        _Toy(horizon=0)
    for noise in (-1e-9, float("nan")):
        with pytest.raises(ValueError, match="obs_noise"):
            _Toy(obs_noise=noise)
    for labels in ([], [[False, True]]):
        with pytest.raises(ValueError, match="labels"):
            _Toy(labels=labels)


def test_reward_anomaly_must_flag_each_system_and_joins_the_labels():
    labels = [False, True, False, False, False]
    env = _Toy(labels=labels, reward_anomaly=RewardBias([False, False, True, False, False], bias=1.0))
    assert env.labels.tolist() == [False, True, True, False, False]
    with pytest.raises(ValueError, match="reward_anomaly"):
        _Toy(labels=labels, reward_anomaly=RewardBias([False, True, True, False], bias=1.0))


def test_done_specs_are_binary_flags_and_the_env_is_batch_locked():
    fleet = registry.make_fleet("cheetah", num_systems=3, num_probe=2, seed=0)
    for key in (keys.DONE, keys.TERMINATED, keys.TRUNCATED):
        assert fleet.full_done_spec[key] == Categorical(2, shape=(2, 1), dtype=torch.bool)
    assert fleet.batch_locked
    td = fleet.reset()
    td[keys.ACTION] = torch.zeros(2, 6)
    with pytest.raises(RuntimeError, match="shape"):
        fleet.step(td[:1])


def _partial_reset(fleet, td, mask):
    """Reset the masked slots, as a collector does: the current data plus a ``_reset`` mask."""
    return fleet.reset(td.set("_reset", torch.tensor(mask).unsqueeze(-1)))


def test_partial_reset_restarts_only_the_masked_slots():
    # every system probed: a masked slot restarts its own system in place, the others go on untouched
    fleet = registry.make_fleet("cheetah", num_systems=4, seed=0)
    td = fleet.reset()
    for _ in range(2):
        td = fleet.step(td.set(keys.ACTION, torch.full((4, 6), 0.3)))["next"]
    before = fleet.physics_state()
    td = _partial_reset(fleet, td, [True, False, False, True])
    assert fleet.system_index.tolist() == [0, 1, 2, 3]
    after = fleet.physics_state()
    np.testing.assert_array_equal(after[[1, 2]], before[[1, 2]])
    assert (after[[0, 3]][:, fleet.layout.qvel] == 0).all() and (before[[0, 3]][:, fleet.layout.qvel] != 0).any()
    td = fleet.step(td.set(keys.ACTION, torch.full((4, 6), 0.3)))["next"]
    assert td[keys.STEP_COUNT].squeeze(-1).tolist() == [1, 3, 3, 1]
    # B < N: masked slots draw systems no other slot holds; the unmasked ones keep theirs
    fleet = registry.make_fleet("cheetah", num_systems=5, num_probe=4, seed=1)
    td = fleet.reset()
    index = fleet.system_index
    g = torch.Generator().manual_seed(0)
    for _ in range(15):
        mask = torch.rand(4, generator=g) < 0.5
        td = _partial_reset(fleet, td, mask.tolist())
        new = fleet.system_index
        assert torch.equal(new[~mask], index[~mask]) and torch.equal(td[keys.SYSTEM_INDEX], new)
        assert new.unique().numel() == 4, new  # a system sits in one slot at a time
        index = new


def test_noise_free_fleet_observes_the_clean_state_and_its_steps_draw_nothing():
    """obs_noise=0: the observation is the state itself, and which systems a reset draws depends on the
    seed and the resets before it, not on how many steps ran in between."""
    kwargs = dict(num_systems=6, num_probe=2, horizon=3, seed=2)
    a, b = registry.make_fleet("cheetah", **kwargs), registry.make_fleet("cheetah", **kwargs)
    drawn_a, drawn_b = [], []
    for steps in (0, 2, 3, 1):
        drawn_a.append(a.reset()[keys.SYSTEM_INDEX].tolist())
        td = b.reset()
        drawn_b.append(td[keys.SYSTEM_INDEX].tolist())
        for _ in range(steps):
            td = b.step(td.set(keys.ACTION, torch.full((2, 6), 0.5)))["next"]
            state = torch.from_numpy(b.physics_state())
            clean = torch.cat([state[:, b.layout.qpos][:, 1:], state[:, b.layout.qvel]], 1).float()
            assert torch.equal(td[keys.OBS], clean)
    assert drawn_a == drawn_b


# ---------------------------------------------------------------------------- FleetEnv construction
def test_fleet_defaults_are_the_documented_ones():
    fleet = FleetEnv(CHEETAH, [None, None, None])
    explicit = FleetEnv(CHEETAH, [None, None, None], horizon=10, obs_noise=0.0, seed=0, num_probe=3)
    assert fleet.horizon == 10 and fleet.obs_noise == 0.0 and fleet.num_probe == 3
    fleet.reset(), explicit.reset()
    np.testing.assert_array_equal(fleet.physics_state(), explicit.physics_state())
    # seed=None seeds deterministically, as 0
    none = FleetEnv(CHEETAH, [None, None, None], seed=None)
    none.reset()
    np.testing.assert_array_equal(none.physics_state(), explicit.physics_state())
    # the action spec's bounds are the actuators' ctrlrange
    ctrlrange = torch.as_tensor(fleet.models[0].actuator_ctrlrange, dtype=torch.float32)
    assert torch.equal(fleet.action_spec.space.low, ctrlrange[:, 0].expand(3, 6))
    assert torch.equal(fleet.action_spec.space.high, ctrlrange[:, 1].expand(3, 6))


def test_make_fleet_defaults_are_the_documented_ones():
    fleet = registry.make_fleet("cheetah", nthread=1)
    assert fleet.num_systems == 1000 and fleet.num_probe == 1000 and fleet.horizon == 10
    assert fleet.obs_noise == 0.0 and fleet.backend == "fast" and fleet.reset_mode == "paper"
    assert torch.equal(fleet.labels, choose_anomalous(1000, 0.1, 0))  # seed 0


def test_seed_none_fleet_with_probing_and_tolerance_replays_seed_zero():
    kwargs = dict(num_probe=2, obs_noise=0.1, tolerance=0.05, horizon=2)
    systems = [None, THICK_CHEETAH, None, None]
    none, zero = FleetEnv(CHEETAH, systems, seed=None, **kwargs), FleetEnv(CHEETAH, systems, seed=0, **kwargs)
    for a, b in zip(none.models, zero.models):
        np.testing.assert_array_equal(a.geom_size, b.geom_size)
    for _ in range(3):
        x, y = none.reset(), zero.reset()
        assert torch.equal(x[keys.SYSTEM_INDEX], y[keys.SYSTEM_INDEX]) and torch.equal(x[keys.OBS], y[keys.OBS])
        np.testing.assert_array_equal(none.physics_state(), zero.physics_state())


@pytest.mark.parametrize("backend", ["fast", "reference"])
def test_single_system_fleet(backend):
    fleet = FleetEnv(CHEETAH, [THICK_CHEETAH], backend=backend, horizon=3, seed=0)
    rollout = fleet.rollout(3)
    assert rollout.shape == (1, 3) and rollout["next", keys.TRUNCATED][:, -1].all()
    assert fleet.labels.tolist() == [True] and torch.isfinite(rollout["next", keys.OBS]).all()


def test_tolerance_spreads_the_fleets_defect_parameters_per_system():
    radius = 0.05  # thick_cheetah's capsules
    geoms = ["torso", "head", "bthigh", "bshin", "bfoot", "fthigh", "fshin", "ffoot"]
    systems = [None, THICK_CHEETAH, None, THICK_CHEETAH]
    fleet = FleetEnv(CHEETAH, systems, tolerance=0.05, seed=3)  # tolerance_of: the fleet's defect
    ids = [mujoco.mj_name2id(fleet.models[0], mujoco.mjtObj.mjOBJ_GEOM, g) for g in geoms]
    nominal = FleetEnv(CHEETAH, [None]).models[0]
    radii = np.stack([m.geom_size[ids, 0] for m in fleet.models])  # [system, geom]
    assert np.unique(radii).size == radii.size  # each system and part its own draw
    for row, d in zip(radii, systems):
        base = nominal.geom_size[ids, 0] if d is None else radius
        assert (np.abs(row / base - 1) <= 0.05).all()
    others = np.setdiff1d(np.arange(nominal.ngeom), ids)
    for m in fleet.models:
        np.testing.assert_array_equal(m.geom_size[others], nominal.geom_size[others])
        np.testing.assert_array_equal(m.geom_friction, nominal.geom_friction)
    # the spread is seeded by tolerance_seed, which defaults to seed
    again = FleetEnv(CHEETAH, systems, tolerance=0.05, seed=8, tolerance_seed=3)
    for a, b in zip(fleet.models, again.models):
        np.testing.assert_array_equal(a.geom_size, b.geom_size)
    # the extremes of [0, 1)
    assert FleetEnv(CHEETAH, systems[:2], tolerance=0.99, seed=0).num_systems == 2
    with pytest.raises(ValueError, match="tolerance"):
        FleetEnv(CHEETAH, systems[:2], tolerance=1.0)
    with pytest.raises(ValueError, match="tolerance_of"):
        FleetEnv(CHEETAH, [None, None], tolerance=0.05)


def test_identical_systems_share_one_compiled_model_across_fleets():
    a, b = FleetEnv(CHEETAH, [None, THICK_CHEETAH]), FleetEnv(CHEETAH, [THICK_CHEETAH, None, THICK_CHEETAH])
    assert a.models[0] is b.models[1] and a.models[1] is b.models[0] is b.models[2]


def test_a_bad_defect_is_refused_when_the_fleet_is_built():
    bad = Defect(geom_radius(["wing"], value=0.1), name="winged")
    # by make_fleet even when no system carries it
    with pytest.raises(DefectError, match="winged.*cheetah"):
        registry.make_fleet("cheetah", num_systems=4, anomaly_ratio=0.0, defect=bad)
    # the systems that carry it are named, at most ten of them
    with pytest.raises(DefectError, match=r"winged' on cheetah systems \[0, 1, 2, 3, 4, 5, 6, 7, 8, 9\]:"):
        FleetEnv(CHEETAH, [bad] * 12)
    # a bad setting is the setting's fault, not the (good) defect's
    with pytest.raises(ValueError, match="^mass='heavy'") as raised:
        registry.make_fleet("cheetah", num_systems=2, mass="heavy")
    assert not isinstance(raised.value, DefectError)


def test_dm_control_resets_draw_a_fresh_start_every_time():
    fleet = FleetEnv(CHEETAH, [None], reset="dm_control", seed=0)
    starts = []
    for _ in range(30):
        fleet.reset()
        starts.append(fleet.physics_state()[0, fleet.layout.qpos])
    assert np.unique(np.stack(starts), axis=0).shape[0] == 30


# ---------------------------------------------------------------------------- sharding
def _shard(factory):
    return pickle.loads(pickle.dumps(factory))()


def test_shard_factories_split_the_fleet_as_documented():
    fleet = registry.make_fleet("cheetah", num_systems=5, anomaly_ratio=0.4, seed=3, nthread=1)
    # k in [1, N]: one shard is the whole fleet, N shards one system each
    (whole,) = [_shard(f) for f in fleet.shard_factories(1)]
    assert whole.system_ids.tolist() == [0, 1, 2, 3, 4] and torch.equal(whole.labels, fleet.labels)
    singles = [_shard(f) for f in fleet.shard_factories(5)]
    assert [s.system_ids.tolist() for s in singles] == [[0], [1], [2], [3], [4]]
    for k in (0, 6):
        with pytest.raises(ValueError, match=f"k={k}"):
            fleet.shard_factories(k)
    # a fleet that probes all: each shard probes all its systems (contiguous, sizes 3 and 2)
    shards = [_shard(f) for f in fleet.shard_factories(2)]
    assert [s.system_ids.tolist() for s in shards] == [[0, 1, 2], [3, 4]]
    assert [s.num_probe for s in shards] == [3, 2]
    assert [_shard(f).num_probe for f in fleet.shard_factories(2, num_probe=1)] == [1, 1]
    # shard i is seeded with seed + 1 + i
    for i, shard in enumerate(shards):
        alone = FleetEnv(CHEETAH, shard.systems, system_ids=shard.system_ids.tolist(), seed=3 + 1 + i)
        shard.reset(), alone.reset()
        np.testing.assert_array_equal(shard.physics_state(), alone.physics_state())
    unseeded = FleetEnv(CHEETAH, [None, None], seed=None)
    assert [_shard(f).system_ids.tolist() for f in unseeded.shard_factories(2)] == [[0], [1]]


def test_shard_factories_split_the_probing_slots():
    fleet = registry.make_fleet("cheetah", num_systems=8, num_probe=4, seed=0, nthread=1)
    assert [_shard(f).num_probe for f in fleet.shard_factories(2)] == [2, 2]  # B // k
    assert [_shard(f).num_probe for f in fleet.shard_factories(2, num_probe=1)] == [1, 1]
    assert [_shard(f).num_probe for f in fleet.shard_factories(4)] == [1, 1, 1, 1]
    with pytest.raises(ValueError, match="smaller than k"):
        registry.make_fleet("cheetah", num_systems=6, num_probe=1, seed=0).shard_factories(2)


def test_a_new_fleet_hands_freed_memory_back_to_the_os_where_libc_can():
    from intersad.backends import _release_freed_memory

    calls = []

    class Libc:
        def malloc_trim(self, pad):
            calls.append(pad)

    _release_freed_memory(Libc())
    _release_freed_memory(object())  # a libc without malloc_trim (not glibc): nothing to do, no error
    _release_freed_memory(None)  # no libc at all (not Linux)
    assert calls == [0]


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc; the fix is glibc's malloc_trim")
def test_fleets_built_one_after_another_do_not_pile_up_memory():
    """An evaluation builds a test fleet per repeat: what a freed fleet held must come back (glibc
    kept ~0.15 MB per system of each, a figure's snapshot evaluation grew to 4 GB)."""
    def rss_mb():
        return int(open(f"/proc/{os.getpid()}/statm").read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20

    sizes = []
    for seed in range(4):
        fleet = registry.make_fleet("walker", num_systems=500, anomaly_ratio=0.1, seed=seed, nthread=1)
        fleet.reset()
        del fleet
        gc.collect()
        sizes.append(rss_mb())
    assert sizes[-1] - sizes[0] < 30, sizes  # ~75 MB per fleet without the release


def test_systems_may_be_bodies_of_their_own_with_labels_given():
    fleet = FleetEnv(CHEETAH, [CHEETAH, None, CHEETAH], labels=[False, True, False], seed=0)
    assert fleet.labels.tolist() == [False, True, False] and fleet.models[0] is fleet.models[1]  # same sizes, shared
    with pytest.raises(ValueError, match="tolerance > 0 with systems given as bodies"):
        FleetEnv(CHEETAH, [CHEETAH, None], tolerance=0.01, tolerance_of=registry.DEFECTS["thick_cheetah"])
    with pytest.raises(ValueError, match="labels: \\(1,\\) entries for 2 systems"):
        FleetEnv(CHEETAH, [CHEETAH, None], labels=[True])


@pytest.mark.parametrize("reset", ["paper", "dm_control"])
def test_a_paired_fleet_starts_systems_of_one_pair_index_alike_and_each_reset_afresh(reset):
    # dm_control's reset settles each body, so only its random draws are shared: nominal bodies there
    systems = [None, None, None] + [THICK_CHEETAH if reset == "paper" else None] * 3
    fleet = FleetEnv(CHEETAH, systems, paired=3, reset=reset, seed=0)
    fleet.reset()
    first = fleet.physics_state()[:, fleet.layout.qpos]
    np.testing.assert_array_equal(first[:3], first[3:])  # the thick bodies start where their pairs do
    assert np.unique(first[:3], axis=0).shape[0] == 3  # three draws, one per pair index
    fleet.reset()
    assert not np.array_equal(fleet.physics_state()[:, fleet.layout.qpos], first)
    unpaired = FleetEnv(CHEETAH, systems, reset=reset, seed=0)
    unpaired.reset()
    assert not np.array_equal(unpaired.physics_state()[:3, unpaired.layout.qpos],
                              unpaired.physics_state()[3:, unpaired.layout.qpos])
    with pytest.raises(ValueError, match="paired=0"):
        FleetEnv(CHEETAH, systems, paired=0)
    one = FleetEnv(CHEETAH, systems, paired=1, reset=reset, seed=0)  # every system from one draw
    one.reset()
    assert np.unique(one.physics_state()[:, one.layout.qpos], axis=0).shape[0] == 1


def test_a_paired_paper_reset_starts_each_system_near_its_own_nominal_pose():
    """The shared draws are offsets, added to each system's nominal pose: ant's free joint starts at its
    nominal height and orientation, not at the offset alone."""
    ant = BODIES["ant"]
    fleet = FleetEnv(ant, [None] * 4, paired=2, seed=0)
    fleet.reset()
    qpos = fleet.physics_state()[:, fleet.layout.qpos]
    qpos0 = fleet.models[0].qpos0
    assert qpos0[2] > 0.1 and np.abs(qpos - qpos0).max() <= 0.1 + 1e-12  # paper: within U(-0.1, 0.1) of nominal
