"""Per-system feature vectors that detectors score, from a fleet's probing trajectories ``[N, T]``.

Kinds: ``"response"`` the states the probe's T actions led to, s_1..s_T, flattened;
``"state"`` the observed states s_0..s_{T-1} flattened (the paper's); ``"trajectory"`` the
(s_t, a_t) pairs flattened (the paper's tau, as the authors' code scored it); ``"embedding"`` the
encoder's output flattened (RQ4); ``"reward"`` the T rewards (InterSAD-R); ``"reward_deviation"``
the T rewards less the system's own median reward over the probe (a probe that holds a system at
one response level leaves a faked or miscalibrated step as the only deviation); the steps a probe
marks ``keys.BLANK`` (``intersad.probes.BlankPages``) are left out of that median and keep their
reward, the deviation from the nothing they expect. "response" is "state"
one step later: it drops s_0, on which no action has acted yet (it carries the reset spread and
the noise), and adds s_T, the response to the last action, which "state" never sees.
``final_state=True`` appends s_T to "state" and "trajectory".
Features never include the ``keys.SYSTEM`` sub-tree: labels are for the metrics only.
"""

from __future__ import annotations

import numpy as np
import torch
from tensordict import TensorDictBase

from intersad import keys

FEATURE_KINDS = ("response", "state", "trajectory", "embedding", "reward", "reward_deviation")


def features(
    td: TensorDictBase,
    kind: str = "state",
    encoder=None,
    *,
    final_state: bool = False,
    embedding_key=keys.EMBEDDING,
) -> np.ndarray:
    """Feature matrix ``[N, F]`` (float64) of the N trajectories in ``td`` (batch ``[N, T]``).

    ``encoder`` is used by ``kind="embedding"`` only (and ignored otherwise, so a caller may pass
    a method's encoder whatever the kind).
    """
    if kind not in FEATURE_KINDS:
        raise ValueError(f"kind must be one of {FEATURE_KINDS}, got {kind!r}")
    if td.batch_dims != 2:
        raise ValueError(f"features expects trajectories of batch [N, T], got batch {tuple(td.batch_size)}")
    if kind == "embedding" and encoder is None:
        raise ValueError("kind='embedding' needs the encoder")
    if final_state and kind not in ("state", "trajectory"):
        raise ValueError(f"final_state applies to 'state' and 'trajectory', not {kind!r}")
    N = td.batch_size[0]
    if kind == "embedding":
        with torch.no_grad():
            out = encoder(td.select(*encoder.in_keys))
        parts = [out.get(embedding_key)]
    elif kind in ("reward", "reward_deviation"):
        reward = td.get((keys.NEXT, keys.REWARD)).reshape(N, -1)
        parts = [reward_deviation(reward, td.get(keys.BLANK, None)) if kind == "reward_deviation" else reward]
    elif kind == "response":
        parts = [td.get((keys.NEXT, keys.OBS))]
    else:
        parts = [td.get(keys.OBS)] + ([td.get(keys.ACTION)] if kind == "trajectory" else [])
        parts = [torch.cat(parts, dim=-1).reshape(N, -1)]
        if final_state:
            parts.append(td.get((keys.NEXT, keys.OBS))[:, -1])
    return torch.cat([p.reshape(N, -1) for p in parts], dim=-1).detach().cpu().double().numpy()


def reward_deviation(reward: torch.Tensor, blank: torch.Tensor | None = None) -> torch.Tensor:
    """``reward [N, T]`` less each row's lower median over its steps not ``blank`` (bool, reshapeable to
    ``[N, T]``; None: none blank), which keep their reward: a blank step expects no response. The lower
    median of an even count is an actual reward, so a step at the typical level deviates by 0; a row
    whose every step is blank has the level 0."""
    blank = torch.zeros_like(reward, dtype=torch.bool) if blank is None else blank.reshape(reward.shape)
    level = torch.where(blank, torch.nan, reward).nanmedian(dim=1, keepdim=True).values.nan_to_num(0.0)
    return torch.where(blank, reward, reward - level)
