"""The user-state layout shared by the recommender-user simulators, and their seeding.

Both simulators (``virtualtaobao``, ``synthetic``) observe a user as VirtualTaobao does, so a policy
or encoder built for one fits the other: a 91-d state = an 88-d multi-one-hot profile (11 groups),
the last response (clicks, second response) and the page count; a 27-d action in [-1, 1]; the
reward is the clicks on a page of ``PAGE_ITEMS`` items, 0..``MAX_CLICKS``.

It must not simulate anything: it holds the layout, the helpers and the ``UsersEnv`` base both
simulators need.
"""

from __future__ import annotations

import hashlib

import torch

from intersad.systems_env import SystemsEnv

GROUP_SIZES = (8, 8, 11, 11, 11, 11, 2, 2, 3, 18, 3)
PROFILE_DIM = sum(GROUP_SIZES)  # 88
OBS_DIM = PROFILE_DIM + 3  # profile, last clicks, last second response, page count
ACTION_DIM = 27
MAX_CLICKS = 10
MAX_SECOND = 9  # VirtualTaobao's second response b is in 0..9
PAGE_ITEMS = 20  # items shown per page (the paper's "10 pages x 20 items")


def derive_seed(seed: int, stream: str) -> int:
    """An independent 63-bit seed for one named random stream of ``seed``.

    Streams seeded with the same integer would replay the same numbers (the fleet's users and its
    anomalies would then be correlated), so each purpose hashes its own name into the seed.
    """
    digest = hashlib.sha256(f"{int(seed)}/{stream}".encode()).digest()
    return int.from_bytes(digest[:8], "little") >> 1


def generator(seed: int, stream: str) -> torch.Generator:
    """A CPU ``torch.Generator`` for the named stream of ``seed`` (see ``derive_seed``)."""
    return torch.Generator().manual_seed(derive_seed(seed, stream))


def sample_profiles(logits: torch.Tensor, gen: torch.Generator) -> torch.Tensor:
    """Softmax each group of ``logits [N, 88]`` and sample one category: a multi-one-hot ``[N, 88]``."""
    if logits.shape[-1] != PROFILE_DIM:
        raise ValueError(f"profile logits have {logits.shape[-1]} columns, expected {PROFILE_DIM}")
    groups = []
    for chunk in logits.split(GROUP_SIZES, dim=-1):
        pick = torch.multinomial(chunk.softmax(-1), 1, generator=gen)
        groups.append(torch.zeros_like(chunk).scatter_(-1, pick, 1.0))
    return torch.cat(groups, dim=-1)


def user_state(profile: torch.Tensor, clicks: torch.Tensor, second: torch.Tensor, page: torch.Tensor) -> torch.Tensor:
    """Concatenate the 91-d state: ``profile [B, 88]``, ``clicks [B]``, ``second [B]``, ``page [B]``."""
    tail = torch.stack([clicks, second, page], dim=-1).to(profile.dtype)
    return torch.cat([profile, tail], dim=-1)


class UsersEnv(SystemsEnv):
    """A fleet of users with this module's state/action layout; a subclass simulates their responses."""

    def __init__(self, num_users: int, *, labels=None, num_probe=None, horizon=10, obs_noise=0.0, seed=0,
                 device="cpu", reward_anomaly=None):
        if num_users < 1:
            raise ValueError(f"num_users={num_users} must be >= 1")
        labels = torch.zeros(num_users, dtype=torch.bool) if labels is None else labels
        super().__init__(labels=labels, obs_dim=OBS_DIM, action_dim=ACTION_DIM, num_probe=num_probe, horizon=horizon,
                         obs_noise=obs_noise, seed=seed, device=device, reward_anomaly=reward_anomaly)
        if seed is None:  # unseeded, the base's generator starts at 0: so do the responses
            self._seed_systems(0)

    # The users' responses draw from a stream of their own (``_responses``, set by ``_seed_systems``):
    # a checkpoint keeps it too, or a resumed run's users would answer differently.
    def rng_state(self) -> dict:
        return {**super().rng_state(), "responses": self._responses.get_state()}

    def set_rng_state(self, state: dict) -> None:
        super().set_rng_state(state)
        self._responses.set_state(state["responses"])
