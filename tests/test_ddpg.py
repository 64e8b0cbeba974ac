"""DDPG baseline training (``intersad.ddpg``) on a toy fleet of linear systems."""

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.envs import ExcludeTransform, TransformedEnv
from torchrl.envs.utils import ExplorationType, check_env_specs, set_exploration_type

from components import registry
from intersad import keys
from intersad.ddpg import make_critic, make_loss, train_ddpg
from intersad.systems_env import SystemsEnv

BEST_ACTION = torch.tensor([0.6, -0.4])
FAST = dict(batch_size=64, warmup_frames=80, critic_hidden=(64, 64), lr_actor=1e-3)


class LinearFleet(SystemsEnv):
    """Systems s' = A_i s + B a (A_i differs per system); reward -||a - a*||^2, best at the known a*."""

    def __init__(self, num_systems=8, horizon=5, labels=None, seed=0):
        labels = torch.zeros(num_systems, dtype=torch.bool) if labels is None else labels
        super().__init__(labels=labels, obs_dim=3, action_dim=2, horizon=horizon, obs_noise=0.01, seed=seed)
        self.A = 0.9 * torch.eye(3) + 0.05 * torch.arange(num_systems).view(-1, 1, 1) / num_systems
        self.B = torch.tensor([[1.0, 0.0], [0.0, 1.0], [0.5, 0.5]])
        self.state = torch.zeros(self.num_probe, 3)

    def _reset_systems(self, system_index, slots):
        self.state[slots] = 0.1 * torch.randn(len(slots), 3, generator=self._generator)
        return self.state[slots]

    def _step_systems(self, action):
        self.state = torch.einsum("bij,bj->bi", self.A[self._slots], self.state) + action @ self.B.T
        reward = -((action - BEST_ACTION) ** 2).sum(-1)
        return self.state.clone(), reward, torch.zeros(self.num_probe, dtype=torch.bool)


class ScrambledSystemFleet(LinearFleet):
    """Same dynamics, but the ``system`` sub-tree holds different labels and indices."""

    def _output(self, obs, reward):
        td = super()._output(obs, reward)
        td[keys.SYSTEM_INDEX] = (td[keys.SYSTEM_INDEX] * 7 + 3) % 1000
        td[keys.LABEL] = ~td[keys.LABEL]
        return td


def make_actor(seed=0):
    torch.manual_seed(seed)
    net = nn.Sequential(nn.Linear(3, 64), nn.ReLU(), nn.Linear(64, 2), nn.Tanh())
    return TensorDictModule(net, in_keys=[keys.OBS], out_keys=[keys.ACTION])


def probe_return(actor, seed=123):
    env = LinearFleet(seed=seed)
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        return env.rollout(env.horizon, actor)[keys.NEXT, keys.REWARD].sum(-2).mean().item()


def params(module):
    return torch.cat([p.detach().flatten() for p in module.parameters()]).clone()


def test_toy_fleet_is_a_valid_env():
    check_env_specs(LinearFleet())


def test_ddpg_improves_the_return_and_trains_the_actor_in_place():
    actor = make_actor()
    before_params, before = params(actor), probe_return(actor)
    best = 0.0  # the return of always playing BEST_ACTION
    logged = []
    trained = train_ddpg(
        LinearFleet(), actor, iterations=30, updates_per_iteration=20, progress=lambda i, m: logged.append(m), **FAST
    )
    after = probe_return(trained)
    assert trained is actor
    assert not torch.allclose(params(actor), before_params)
    assert before < -1.0  # the untrained actor is far from a*
    assert after - before > 0.75 * (best - before), (before, after)  # closes most of the gap to the optimum
    assert len(logged) == 30 and logged[-1]["updates"] > 0 and "loss_value" in logged[-1]
    assert probe_return(trained) == after  # the returned actor probes deterministically


def test_truncation_bootstraps_and_termination_does_not():
    env = LinearFleet()
    loss, _ = make_loss(make_actor(), make_critic(env, (16,)), gamma=0.9)
    n = 4
    td = TensorDict(
        {
            keys.OBS: torch.randn(n, 3),
            keys.ACTION: torch.rand(n, 2) * 2 - 1,
            keys.NEXT: {
                keys.OBS: torch.randn(n, 3),
                keys.REWARD: torch.ones(n, 1),
                keys.DONE: torch.ones(n, 1, dtype=torch.bool),
                keys.TRUNCATED: torch.ones(n, 1, dtype=torch.bool),
                keys.TERMINATED: torch.zeros(n, 1, dtype=torch.bool),
            },
        },
        [n],
    )
    # r + gamma * Q'(s', mu'(s')) computed by hand with the target networks
    with loss.target_actor_network_params.to_module(loss.actor_network):
        next_td = loss.actor_network(td[keys.NEXT].clone())
    with loss.target_value_network_params.to_module(loss.value_network):
        q_next = loss.value_network(next_td)["state_action_value"]
    truncated_target = loss.value_estimator.value_estimate(td.clone())
    torch.testing.assert_close(truncated_target, 1.0 + 0.9 * q_next)
    assert (truncated_target - 1.0).abs().min() > 0  # it bootstraps through the truncation
    td[keys.NEXT, keys.TERMINATED] = torch.ones(n, 1, dtype=torch.bool)
    torch.testing.assert_close(loss.value_estimator.value_estimate(td.clone()), torch.ones(n, 1))


def test_training_never_reads_the_system_subtree():
    short = dict(iterations=4, updates_per_iteration=5, **FAST)
    # removing the sub-tree from the data path breaks nothing
    env = TransformedEnv(LinearFleet(), ExcludeTransform(keys.SYSTEM_INDEX, keys.LABEL, keys.UNSTABLE))
    rollout = env.rollout(2)
    assert rollout[keys.SYSTEM].is_empty() and rollout[keys.NEXT, keys.SYSTEM].is_empty()
    train_ddpg(env, make_actor(), **short)
    # and different labels / indices give the very same actor
    plain = train_ddpg(LinearFleet(), make_actor(), **short)
    scrambled = train_ddpg(ScrambledSystemFleet(labels=torch.rand(8) < 0.5), make_actor(), **short)
    torch.testing.assert_close(params(plain), params(scrambled), rtol=0, atol=0)


def test_ou_exploration_and_bad_arguments():
    actor = make_actor()
    before = params(actor)
    train_ddpg(LinearFleet(), actor, iterations=3, updates_per_iteration=5, exploration="ou", **FAST)
    assert not torch.allclose(params(actor), before)
    with pytest.raises(ValueError, match="exploration"):
        train_ddpg(LinearFleet(), make_actor(), iterations=1, exploration="epsilon")


def test_trains_the_project_policy_on_the_cheetah_fleet():
    policies = pytest.importorskip("components.policies")
    env = registry.make_fleet("cheetah", num_systems=8, anomaly_ratio=0.0, num_probe=8, horizon=10, obs_noise=0.05)
    actor = policies.make_policy(env.observation_spec[keys.OBS].shape[-1], env.action_spec.shape[-1], hidden=(32, 32))
    before = params(actor)
    logged = []
    train_ddpg(env, actor, iterations=3, updates_per_iteration=5, progress=lambda i, m: logged.append(m), **FAST)
    assert not torch.allclose(params(actor), before)
    assert all(torch.isfinite(torch.tensor(m["return"])) for m in logged) and logged[-1]["updates"] == 15


@pytest.mark.parametrize("exploration", ["gaussian", "ou"])
def test_an_interrupted_ddpg_resumes_to_the_uninterrupted_actor(tmp_path, exploration):
    """Stopped after iteration 7 of 8 (past the warm-up: the networks, targets and optimisers have
    state) and resumed from its checkpoint, DDPG ends on the same actor, bit for bit."""
    from components.policies import make_policy
    from intersad.checkpoint import Checkpointer

    def run(directory, iterations):
        torch.manual_seed(0)
        env = registry.make_fleet("cheetah", num_systems=40, anomaly_ratio=0.0, num_probe=16, obs_noise=0.02, seed=0)
        actor = make_policy(17, 6, hidden=(32, 32))
        train_ddpg(env, actor, iterations=iterations, updates_per_iteration=5, seed=0, exploration=exploration,
                   checkpointer=Checkpointer(directory, body="cheetah"), checkpoint_every=1)
        return [p.detach().clone() for p in actor.parameters()]

    straight = run(tmp_path / "a", 8)
    run(tmp_path / "b", 7)
    for a, b in zip(straight, run(tmp_path / "b", 8)):
        assert torch.equal(a, b)


def test_ddpg_logs_every_iteration_under_its_name():
    from components.policies import make_policy

    class Recorder:
        def __init__(self):
            self.rows = []

        def log_scalar(self, key, value, step):
            self.rows.append((key, step))

    logger = Recorder()
    env = registry.make_fleet("cheetah", num_systems=20, anomaly_ratio=0.0, num_probe=8, horizon=5, seed=0)
    train_ddpg(env, make_policy(17, 6, hidden=(16, 16)), iterations=3, updates_per_iteration=2, warmup_frames=40,
               batch_size=16, seed=0, logger=logger, name="DDPG/seed0")
    assert {step for _, step in logger.rows} == {1, 2, 3}
    for key in ("return", "frames", "updates", "time/elapsed"):
        assert {step for k, step in logger.rows if k == f"DDPG/seed0/{key}"} == {1, 2, 3}, key
    assert {step for k, step in logger.rows if k == "DDPG/seed0/loss_value"} == {1, 2, 3}  # 40 frames per iteration
