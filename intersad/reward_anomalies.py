"""Reward anomalies: what the observer of a defective system receives instead of its true reward.

Each mechanism plugs into ``SystemsEnv(reward_anomaly=...)``: it carries ``anomalous`` (bool
``[N]``, ORed into the fleet's labels), ``reset(system_index, slots, generator)`` called when
systems enter probing slots, and ``__call__(reward [B], system_index [B], step [B], generator)``
applied to every step's reward (``step``: steps taken before this one). Randomness comes only from
the environment's ``generator``, so a seeded fleet replays the same anomalies.

- ``FakeClicks``: the InterSAD paper's fake-clicking users (recommender fleets).
- ``RewardBias`` / ``RewardScale``: a biased or mis-scaled reward sensor (robot fleets).

It must not touch observations or actions, and nothing here is read by training.
"""

from __future__ import annotations

import math

import torch


def _as_mask(anomalous) -> torch.Tensor:
    mask = torch.as_tensor(anomalous, dtype=torch.bool)
    if mask.ndim != 1 or mask.numel() == 0:
        raise ValueError(f"anomalous must be a non-empty 1-d bool tensor, got shape {tuple(mask.shape)}")
    return mask


class FakeClicks:
    """Users who fake clicks on ``ratio`` of the items recommended to them over a probe.

    The paper's protocol: a probe shows ``horizon`` pages of ``items_per_page`` items (10 x 20 = 200);
    a fake-clicker fakes ``k = round(ratio * horizon * items_per_page)`` of them, i.e. on ``k``
    pages of the probe it reports one click more, or one click fewer (only where it had a click:
    a user cannot un-click nothing). ``ratio`` 0.005 / 0.01 / 0.015 -> k = 1 / 2 / 3 pages.

    As in the authors' code (InterSAD, EPGR/LSTM_PAD_type2.py ``Virtual_User``), each fake-clicker
    is for good either an inflater (+1) or a deflater (-1), drawn 50/50 from ``seed`` at
    construction, and the faked pages are drawn afresh for every probe (at ``reset``) from the
    environment's generator. Unlike that code, which drew the pages with replacement, the ``k``
    pages are distinct, so exactly ``k`` pages are faked. Clicks are clamped to ``0..max_clicks``:
    an inflater's extra click on a full page (10 of 10 clickable) leaves no trace.

    Args:
        anomalous: bool ``[N]``, the fake-clickers.
        ratio: fraction of the probe's items faked, in [0, 1]; ``k`` must not exceed ``horizon``.
        horizon: pages per probe (the environment's ``horizon``).
        items_per_page: items per page.
        max_clicks: the most clicks a page can get.
        seed: seeds the inflater/deflater draw.
    """

    def __init__(self, anomalous, ratio: float, *, horizon: int = 10, items_per_page: int = 20,
                 max_clicks: int = 10, seed: int = 0):
        self.anomalous = _as_mask(anomalous)
        if not 0.0 <= ratio <= 1.0:
            raise ValueError(f"ratio={ratio} must be in [0, 1]")
        self.num_faked = math.floor(ratio * horizon * items_per_page + 0.5)
        if self.num_faked > horizon:
            raise ValueError(
                f"ratio={ratio} fakes {self.num_faked} of {horizon * items_per_page} items, more than one "
                f"per page over horizon={horizon} pages"
            )
        self.ratio = ratio
        self.horizon = int(horizon)
        self.max_clicks = max_clicks
        gen = torch.Generator().manual_seed(seed)
        inflate = torch.rand(self.anomalous.numel(), generator=gen) < 0.5
        self.sign = torch.where(inflate, 1.0, -1.0) * self.anomalous  # +1 / -1, 0 for normal users
        self._faked = torch.zeros(self.anomalous.numel(), self.horizon, dtype=torch.bool)  # [N, T]

    def reset(self, system_index: torch.Tensor, slots: torch.Tensor, generator: torch.Generator) -> None:
        # Drawn for every entering system, normal or not, so that which users are anomalous does
        # not shift the environment's random stream.
        order = torch.rand(system_index.numel(), self.horizon, generator=generator).argsort(dim=-1)
        faked = torch.zeros(system_index.numel(), self.horizon, dtype=torch.bool)
        faked.scatter_(-1, order[:, : self.num_faked], True)
        self._faked[system_index] = faked

    def __call__(self, reward: torch.Tensor, system_index: torch.Tensor, step: torch.Tensor,
                 generator: torch.Generator) -> torch.Tensor:
        reward = torch.as_tensor(reward).reshape(-1)
        inside = step < self.horizon
        faked = inside & self._faked[system_index, step.clamp(max=self.horizon - 1)]
        delta = torch.where(faked, self.sign[system_index], 0.0)
        return (reward + delta).clamp(0, self.max_clicks)


class RewardBias:
    """A biased reward sensor: anomalous systems report ``reward + bias``."""

    def __init__(self, anomalous, bias: float):
        self.anomalous = _as_mask(anomalous)
        if not math.isfinite(bias):
            raise ValueError(f"bias={bias} must be finite")
        self.bias = float(bias)

    def reset(self, system_index, slots, generator) -> None:
        """Stateless: nothing to draw when systems enter slots."""

    def __call__(self, reward, system_index, step, generator) -> torch.Tensor:
        reward = torch.as_tensor(reward).reshape(-1)
        return reward + self.bias * self.anomalous[system_index]


class RewardScale:
    """A mis-scaled reward sensor: anomalous systems report ``reward * scale``."""

    def __init__(self, anomalous, scale: float):
        self.anomalous = _as_mask(anomalous)
        if not math.isfinite(scale):
            raise ValueError(f"scale={scale} must be finite")
        self.scale = float(scale)

    def reset(self, system_index, slots, generator) -> None:
        """Stateless: nothing to draw when systems enter slots."""

    def __call__(self, reward, system_index, step, generator) -> torch.Tensor:
        reward = torch.as_tensor(reward).reshape(-1)
        return torch.where(self.anomalous[system_index], reward * self.scale, reward)
