"""The learned probing policy (the open-loop probes of the search and of the baselines: ``intersad/probes.py``).

A policy is a TensorDict module reading ``keys.OBS`` and writing ``keys.ACTION``. Policies only
choose actions: they must not read the ``keys.SYSTEM`` sub-tree (labels, system index), and they
hold no exploration noise (InterSAD probes deterministically).
"""

from __future__ import annotations

import torch
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.modules import MLP, TanhModule

from intersad import keys


def make_policy(
    obs_dim: int,
    action_dim: int,
    hidden: tuple[int, ...] = (400, 300),
    *,
    action_low: float | torch.Tensor = -1.0,
    action_high: float | torch.Tensor = 1.0,
    head_init_scale: float = 3e-3,
    obs_key=keys.OBS,
    action_key=keys.ACTION,
) -> TensorDictSequential:
    """The paper's policy mu(s): MLP with ReLU, tanh head scaled to ``[action_low, action_high]``.

    The last layer's weights and bias start in U(-head_init_scale, head_init_scale) (DDPG's
    3e-3), so the first probes are near the middle of the action box and SEN starts from a
    nearly constant open-loop probe. (The authors' code used an orthogonal init scaled by 1e-3.)
    Works on any leading batch shape, e.g. ``[B]`` inside a collector and ``[B, T]`` in SEN.
    """
    mlp = MLP(in_features=obs_dim, out_features=action_dim, num_cells=list(hidden), activation_class=nn.ReLU)
    head = mlp[-1]
    nn.init.uniform_(head.weight, -head_init_scale, head_init_scale)
    nn.init.uniform_(head.bias, -head_init_scale, head_init_scale)
    low = torch.as_tensor(action_low, dtype=torch.float32).expand(action_dim).clone()
    high = torch.as_tensor(action_high, dtype=torch.float32).expand(action_dim).clone()
    return TensorDictSequential(
        TensorDictModule(mlp, in_keys=[obs_key], out_keys=[action_key]),
        TanhModule(in_keys=[action_key], low=low, high=high),
    )
