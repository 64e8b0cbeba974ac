"""RRA, round-robin outlier-arm identification, on synthetic bandits and on a user fleet."""

import pytest
import torch

from components.rra import RRA, env_pull
from components.users import SyntheticUsersEnv, make_users


def _bernoulli(p, seed=0):
    gen = torch.Generator().manual_seed(seed)
    return lambda arms: (torch.rand(arms.numel(), generator=gen) < p[arms]).float()


def test_rra_finds_planted_bernoulli_outlier_and_stops():
    p = torch.full((20,), 0.2)
    p[:10] += 0.05
    p[3] = 0.9
    rra = RRA(k=2.0, delta=0.1, reward_range=1.0, max_rounds=20_000).fit(_bernoulli(p), 20)
    assert rra.decision_scores_.argmax() == 3
    assert rra.labels_.nonzero().flatten().tolist() == [3]
    assert not rra.active_.any() and rra.num_rounds_ < 20_000  # stopped on its own
    assert rra.num_pulls_ == 20 * rra.num_rounds_


def test_rra_scores_gaussian_outlier_highest_within_budget():
    gen = torch.Generator().manual_seed(1)
    mu = torch.zeros(100)
    mu[42] = 1.0
    rra = RRA(k=1.0, reward_range=6.0, max_rounds=50)
    rra = rra.fit(lambda arms: mu[arms] + torch.randn(arms.numel(), generator=gen), 100)
    assert rra.decision_scores_.argmax() == 42 and rra.num_rounds_ == 50


def test_rra_on_users_pulls_pages():
    env = make_users(SyntheticUsersEnv, 100, anomaly_ratio=0.1, seed=0)
    rra = RRA(reward_range=10.0, max_rounds=25).fit(env_pull(env, shared_actions=True), env.num_systems)
    assert rra.decision_scores_.shape == (100,) and rra.num_pulls_ == 2500
    assert torch.isfinite(rra.decision_scores_).all()
    with pytest.raises(ValueError, match="num_probe"):
        env_pull(make_users(SyntheticUsersEnv, 100, num_probe=10))
