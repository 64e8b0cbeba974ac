"""Open-loop probes: a fixed action sequence every system plays, and the random probes of the baselines.

These are the framework's own probes: the probe search (``intersad/probe_search.py``) returns an
``OpenLoopSequence``, the random-probing baselines (``intersad/evaluation.py``) play the other two;
``BlankPages`` (``blank_pages``) interleaves pages nobody responds to into a (trained) policy's probe,
and ``ActionGain`` scales its actions (by the gain ``intersad.steadiness`` chooses).
Every probe is a TensorDict module writing ``keys.ACTION``; it must not read the ``keys.SYSTEM``
sub-tree (labels, system index).
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from intersad import keys


class OpenLoopSequence(TensorDictModuleBase):
    """A fixed action sequence ``[T, action_dim]``, played open loop by every system.

    All systems receive the identical activation, so their responses differ only through the
    systems themselves and the noise. Step t reads ``keys.STEP_COUNT``, which in the policy's input
    is the number of steps already taken (0 at reset), shape ``[..., 1]``. The sequence is a
    buffer: it is saved and loaded with the module's state dict.
    """

    def __init__(self, actions: torch.Tensor):
        super().__init__()
        actions = torch.as_tensor(actions, dtype=torch.float32)
        if actions.ndim != 2:
            raise ValueError(f"{type(self).__name__}: actions must be [T, action_dim], "
                             f"got shape {tuple(actions.shape)}")
        self.in_keys = [keys.STEP_COUNT]
        self.out_keys = [keys.ACTION]
        self.register_buffer("actions", actions.clone())
        # how a checkpoint rebuilds it (components.registry.PROBES) before loading the sequence
        self.build_spec = {"part": "probe", "value": "open_loop",
                           "context": {"horizon": actions.shape[0], "action_dim": actions.shape[1]}}

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        step = tensordict.get(keys.STEP_COUNT)[..., 0]
        T = self.actions.shape[0]
        if (step < 0).any() or (step >= T).any():
            raise IndexError(f"{type(self).__name__}: step_count {step.max().item()} "
                             f"outside the sequence of length T={T}")
        tensordict.set(keys.ACTION, self.actions[step])
        return tensordict


class SharedRandomSequence(OpenLoopSequence):
    """One uniform random action sequence ``[T, action_dim]`` (seeded), played open loop by every
    system: the random-probing baseline (RS-*)."""

    def __init__(self, T: int, action_dim: int, seed: int = 0, low: float | torch.Tensor = -1.0,
                 high: float | torch.Tensor = 1.0):
        generator = torch.Generator().manual_seed(int(seed))
        low = torch.as_tensor(low, dtype=torch.float32).expand(action_dim)
        high = torch.as_tensor(high, dtype=torch.float32).expand(action_dim)
        super().__init__(low + (high - low) * torch.rand(int(T), action_dim, generator=generator))


class PerSystemRandom(TensorDictModuleBase):
    """Independent uniform random actions for every system and step (seeded).

    The "independent random probing" control: each call draws fresh actions of shape
    ``tensordict.batch_size + (action_dim,)`` from its own generator, so a run is reproducible
    for a given seed and sequence of calls. It reads nothing from the input.
    """

    def __init__(self, action_dim: int, seed: int = 0, low: float | torch.Tensor = -1.0,
                 high: float | torch.Tensor = 1.0):
        super().__init__()
        self.in_keys = []
        self.out_keys = [keys.ACTION]
        self.action_dim = int(action_dim)
        self.generator = torch.Generator().manual_seed(int(seed))
        self.register_buffer("low", torch.as_tensor(low, dtype=torch.float32).expand(action_dim).clone())
        self.register_buffer("high", torch.as_tensor(high, dtype=torch.float32).expand(action_dim).clone())

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        u = torch.rand(*tensordict.batch_size, self.action_dim, generator=self.generator)
        tensordict.set(keys.ACTION, self.low + (self.high - self.low) * u.to(self.low.device))
        return tensordict


class BlankPages(TensorDictModuleBase):
    """``policy`` with every ``every``-th step (steps ``every - 1``, ``2 every - 1``, ...) replaced by the
    action 0: for a user simulator where that page draws no response from anyone (the synthetic
    users: interest ``<w, 0> = 0``, below the first click's threshold, whatever the noise).

    Why: a faked click up on a page nobody clicks stands out without noise, while a faked click
    fewer needs a page with clicks to take one from; the policy's pages between keep showing those.
    The policy is called on every step (a closed-loop policy reads what the blank pages did) and
    only its action on a blank step is overwritten. Reads ``keys.STEP_COUNT`` beside the policy's
    inputs; writes what the policy writes and ``keys.BLANK``, which steps it blanked (so
    ``features(kind="reward_deviation")`` measures a system's level on the other steps only).
    """

    def __init__(self, policy, every: int):
        super().__init__()
        if not (isinstance(every, int) and every >= 1):
            raise ValueError(f"BlankPages: every must be an int >= 1, got {every!r}")
        self.policy, self.every = policy, every
        self.in_keys = list(dict.fromkeys([*policy.in_keys, keys.STEP_COUNT]))
        self.out_keys = list(dict.fromkeys([*policy.out_keys, keys.BLANK]))

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        tensordict = self.policy(tensordict)
        blank = is_blank(tensordict.get(keys.STEP_COUNT), self.every)  # [..., 1]
        action = tensordict.get(keys.ACTION)
        tensordict.set(keys.ACTION, torch.where(blank, torch.zeros_like(action), action))
        return tensordict.set(keys.BLANK, blank)


def is_blank(step, every: int):
    """Whether step ``step`` (an int, or a tensor of them) is one of ``BlankPages(every)``'s blank steps."""
    return step % every == every - 1


def blank_pages(policy, every: int):
    """``policy`` as tested with ``every``'s blank pages (``BlankPages``); ``every=0``: ``policy`` itself."""
    return BlankPages(policy, every) if every else policy


class ActionGain(TensorDictModuleBase):
    """``policy`` with its action multiplied by ``gain`` in (0, 1], so it stays in the action box (a
    closed-loop policy still reads what the scaled pages did). Why: a trained probe can hold its
    systems near a response threshold, where the page's noise flips normal systems; a smaller gain
    moves them into the middle of a response band, where only a faked response changes the count
    (``intersad.steadiness`` picks it, label-free)."""

    def __init__(self, policy, gain: float):
        super().__init__()
        if isinstance(gain, bool) or not isinstance(gain, (int, float)) or not 0 < gain <= 1:
            raise ValueError(f"ActionGain: gain must be a number in (0, 1], got {gain!r}")
        self.policy, self.gain = policy, float(gain)
        self.in_keys, self.out_keys = list(policy.in_keys), list(policy.out_keys)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        tensordict = self.policy(tensordict)
        return tensordict.set(keys.ACTION, tensordict.get(keys.ACTION) * self.gain)
