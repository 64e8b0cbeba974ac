"""Encoders and decoders of system trajectories, as TensorDict modules on batches ``[B, T]``.

An encoder maps a system's T-step (observation, action) sequence to its embedding
``keys.EMBEDDING [B, T, d]``: every encoder here emits d numbers per step, so the system embedding
u_i of the paper is the flattened T x d sequence (the paper's D = T * d, e.g. 160 for cheetah).
A decoder maps the embedding back to a target sequence: the (s, a) trajectory for InterSAD-T
(``keys.RECONSTRUCTION [B, T, obs_dim + action_dim]``) or the reward for InterSAD-R
(``keys.REWARD_PRED [B, T, 1]``, the shape of ``("next", keys.REWARD)``).

Encoders and decoders are built from sequence models (``[..., T, in] -> [..., T, out]``, constructor
``(in_dim, out_dim, hidden, horizon=None, **kw)``): ``LSTMSeq``, ``GRUSeq``, ``MLPSeq``,
``TransformerSeq``. ``make_encoder`` / ``make_decoder`` take the class; a config names it
(``model.encoder: gru``, short names in ``components/registry.py``) or gives a class of the user's
own by ``_target_``.

The encoder owns an optional fixed affine normaliser of the observations (velocities dwarf
positions): identity until ``Encoder.fit_normalizer(td)`` fits loc/scale once from a batch; the
values are then buffers, saved with the state dict, never updated by an optimizer. Actions pass
through unnormalised (they are already bounded by the action spec), so the gradient SEN sends
through the actions is untouched. Nothing here reads the ``keys.SYSTEM`` sub-tree.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.modules import MLP

from intersad import keys
from intersad.stacking import is_vmapped, member_linear, member_rows

#: Per-body (LSTM hidden H, per-step embedding d) of the paper; hopper is sized like walker.
BODY_SIZES = {
    "cheetah": (32, 16),
    "walker": (32, 14),
    "hopper": (32, 14),
    "quadruped": (64, 18),
    "ant": (64, 18),
}
DEFAULT_SIZES = BODY_SIZES["cheetah"]
REWARD_HIDDEN = 256  # InterSAD-R's LSTM width


def _apply_on_sequences(fn, x: torch.Tensor) -> torch.Tensor:
    """Run ``fn`` on ``x [..., T, F]`` as one batch of sequences ``[N, T, F]`` (a population's
    members stay member-major: ``intersad.stacking``)."""
    lead, (T, F) = x.shape[:-2], x.shape[-2:]
    y = fn(x.reshape(-1, T, F))
    return y.reshape(*lead, T, y.shape[-1])


# ---------------------------------------------------------------------- sequence models
class _RecurrentSeq(nn.Module):
    """Linear -> 1-layer RNN(H) -> Linear at every step (the paper's encoder and decoder)."""

    rnn_class: type[nn.RNNBase]
    member_batched = True  # intersad.stacking: runs on a population's stacked weights too

    def __init__(self, in_dim: int, out_dim: int, hidden: int, horizon: int | None = None,
                 init_scale: float | None = None):
        super().__init__()
        self.input_layer = nn.Linear(in_dim, hidden)
        self.rnn = self.rnn_class(hidden, hidden, num_layers=1, batch_first=True)
        self.output_layer = nn.Linear(hidden, out_dim)
        if init_scale is not None:  # the authors' code: orthogonal weights scaled by 1e-3, zero bias
            for layer in (self.input_layer, self.output_layer):
                nn.init.orthogonal_(layer.weight)
                layer.weight.data.mul_(init_scale)
                nn.init.zeros_(layer.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return _apply_on_sequences(lambda s: self.output_layer(self._recur(self.input_layer(s))), x)

    def _recur(self, x: torch.Tensor) -> torch.Tensor:
        w = self.rnn.weight_hh_l0
        if w.dim() == 2 and not is_vmapped(w):
            return self.rnn(x)[0]
        # A population's stacked weights (intersad.stacking), or under torch.vmap, where torch's
        # fused RNN kernel has no batching rule: the same recurrence, step by step, in as few ops as it takes.
        return torch.stack(list(self._unrolled(x)), 1)


class LSTMSeq(_RecurrentSeq):
    rnn_class = nn.LSTM

    def _unrolled(self, x):  # nn.LSTM's gates i, f, g, o; from h = c = 0
        rnn, H = self.rnn, self.rnn.hidden_size
        gates_x = member_linear(x, rnn.weight_ih_l0, rnn.bias_ih_l0 + rnn.bias_hh_l0)
        h, c = None, None
        for t in range(x.shape[1]):
            gates = gates_x[:, t] if h is None else gates_x[:, t] + member_linear(h, rnn.weight_hh_l0)
            s, g = torch.sigmoid(gates), torch.tanh(gates[:, 2 * H:3 * H])
            c = s[:, :H] * g if c is None else torch.addcmul(s[:, H:2 * H] * c, s[:, :H], g)
            h = s[:, 3 * H:] * torch.tanh(c)
            yield h


class GRUSeq(_RecurrentSeq):
    rnn_class = nn.GRU

    def _unrolled(self, x):  # nn.GRU's gates r, z, n; from h = 0
        rnn, H = self.rnn, self.rnn.hidden_size
        gates_x = member_linear(x, rnn.weight_ih_l0, rnn.bias_ih_l0)
        h = x.new_zeros(x.shape[0], H)
        for t in range(x.shape[1]):
            gates_h = member_linear(h, rnn.weight_hh_l0, rnn.bias_hh_l0)
            rz = torch.sigmoid(gates_x[:, t, :2 * H] + gates_h[:, :2 * H])
            n = torch.tanh(torch.addcmul(gates_x[:, t, 2 * H:], rz[:, :H], gates_h[:, 2 * H:]))
            h = torch.lerp(n, h, rz[:, H:])  # (1 - z) n + z h
            yield h


class MLPSeq(nn.Module):
    """Flatten the T x in sequence, MLP with ReLU, unflatten to T x out.

    Hidden layers are ``hidden * horizon`` wide (H units per step, like the recurrent models).
    The horizon is fixed at construction.
    """

    member_batched = True  # intersad.stacking: its layers are nn.Linear, run on stacked weights too

    def __init__(self, in_dim: int, out_dim: int, hidden: int, horizon: int | None = None, depth: int = 2):
        super().__init__()
        if horizon is None:
            raise ValueError("MLPSeq needs the probing horizon T (pass horizon=...)")
        self.horizon, self.out_dim = int(horizon), out_dim
        self.mlp = MLP(in_features=in_dim * self.horizon, out_features=out_dim * self.horizon,
                       num_cells=[hidden * self.horizon] * depth, activation_class=nn.ReLU)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.shape[-2] != self.horizon:
            raise ValueError(f"MLPSeq was built for T={self.horizon}, got a sequence of length {x.shape[-2]}")
        y = self.mlp(x.flatten(-2))
        return y.unflatten(-1, (self.horizon, self.out_dim))


class TransformerSeq(nn.Module):
    """Linear + learned position embedding -> Transformer encoder layers (no dropout) -> Linear.

    Attention is bidirectional over the T steps. Dropout is off so that SEN and evaluation see
    the same deterministic map.
    """

    def __init__(self, in_dim: int, out_dim: int, hidden: int, horizon: int | None = None, num_layers: int = 1,
                 nhead: int = 4):
        super().__init__()
        if horizon is None:
            raise ValueError("TransformerSeq needs the probing horizon T (pass horizon=...)")
        self.input_layer = nn.Linear(in_dim, hidden)
        self.position = nn.Parameter(torch.zeros(int(horizon), hidden))
        layer = nn.TransformerEncoderLayer(hidden, nhead, dim_feedforward=2 * hidden, dropout=0.0, batch_first=True)
        self.transformer = nn.TransformerEncoder(layer, num_layers, enable_nested_tensor=False)
        self.output_layer = nn.Linear(hidden, out_dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.shape[-2] > self.position.shape[0]:
            raise ValueError(f"TransformerSeq was built for T<={self.position.shape[0]}, got length {x.shape[-2]}")

        def run(s):
            h = self.input_layer(s) + self.position[: s.shape[1]]
            return self.output_layer(self.transformer(h))

        return _apply_on_sequences(run, x)


def _sequence_model(model: type, in_dim: int, out_dim: int, hidden: int, horizon: int | None, **kw) -> nn.Module:
    if not (isinstance(model, type) and issubclass(model, nn.Module)):
        raise TypeError(f"sequence model {model!r}: expected an nn.Module class such as LSTMSeq "
                        f"(short names: components/registry.py ENCODERS)")
    return model(in_dim, out_dim, hidden, horizon=horizon, **kw)


def _sizes(body: str | None, hidden: int | None, embed_dim: int | None) -> tuple[int, int]:
    if body is not None and body not in BODY_SIZES:
        raise KeyError(f"unknown body {body!r}; known: {sorted(BODY_SIZES)}")
    H, d = BODY_SIZES[body] if body is not None else DEFAULT_SIZES
    return (H if hidden is None else hidden), (d if embed_dim is None else embed_dim)


# ---------------------------------------------------------------------- encoder
class AffineNormalizer(nn.Module):
    """``x -> (x - loc) / scale`` with fixed buffers; identity until ``fit``."""

    member_batched = True

    def __init__(self, dim: int):
        super().__init__()
        self.register_buffer("loc", torch.zeros(dim))
        self.register_buffer("scale", torch.ones(dim))

    @torch.no_grad()
    def fit(self, x: torch.Tensor, eps: float = 1e-6) -> AffineNormalizer:
        x = x.reshape(-1, self.loc.shape[0]).to(self.loc)
        std = x.std(0, unbiased=False)
        # in place, so that views of the buffers (e.g. a loss's detached parameters) see the fit
        self.loc.copy_(x.mean(0))
        self.scale.copy_(torch.where(std > eps, std, torch.ones_like(std)))  # constant dims: leave unscaled
        return self

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.loc.dim() == 1:
            return (x - self.loc) / self.scale
        rows = member_rows(x, self.loc.shape[0])  # a population's buffers [K, d] (intersad.stacking)
        return ((rows - self.loc.unsqueeze(1)) / self.scale.unsqueeze(1)).reshape(x.shape)


class _TrajectoryEncoder(nn.Module):
    member_batched = True

    def __init__(self, obs_dim: int, seq: nn.Module):
        super().__init__()
        self.normalizer = AffineNormalizer(obs_dim)
        self.seq = seq

    def forward(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return self.seq(torch.cat([self.normalizer(obs), action], dim=-1))


class Encoder(TensorDictModule):
    """Reads (observation, action) ``[B, T, *]``, writes the embedding ``[B, T, d]``.

    ``fit_normalizer(td)`` fits the observation normaliser once (e.g. on the first collected
    batch, or better a random-probing batch, whose states cover more of the state space than
    the near-constant initial policy's).
    """

    member_batched = True

    def fit_normalizer(self, tensordict: TensorDictBase) -> Encoder:
        self.module.normalizer.fit(tensordict.get(self.in_keys[0]))
        return self

    @property
    def normalizer(self) -> AffineNormalizer:
        return self.module.normalizer


def make_encoder(
    model: type,
    obs_dim: int,
    action_dim: int,
    *,
    body: str | None = None,
    hidden: int | None = None,
    embed_dim: int | None = None,
    horizon: int | None = None,
    obs_key=keys.OBS,
    action_key=keys.ACTION,
    out_key=keys.EMBEDDING,
    **kw,
) -> Encoder:
    """An encoder over the sequence model class ``model``; sizes (H, d) from ``body`` unless given (default cheetah's).

    ``horizon`` (T) is required by ``MLPSeq`` and ``TransformerSeq``; extra ``kw`` go to the sequence model
    (e.g. ``init_scale=1e-3`` for the authors' LSTM init, ``depth`` for "mlp").
    """
    H, d = _sizes(body, hidden, embed_dim)
    seq = _sequence_model(model, obs_dim + action_dim, d, H, horizon, **kw)
    return Encoder(_TrajectoryEncoder(obs_dim, seq), in_keys=[obs_key, action_key], out_keys=[out_key])


def make_decoder(
    model: type,
    obs_dim: int,
    action_dim: int,
    *,
    target: str = "trajectory",
    body: str | None = None,
    hidden: int | None = None,
    embed_dim: int | None = None,
    horizon: int | None = None,
    in_key=keys.EMBEDDING,
    out_key=None,
    **kw,
) -> TensorDictModule:
    """A decoder over the sequence model class ``model``, reading the embedding ``[B, T, d]``.

    ``target="trajectory"``: reconstructs cat(observation, action) into ``keys.RECONSTRUCTION
    [B, T, obs_dim + action_dim]``, hidden H from ``body`` like the encoder.
    ``target="reward"``: predicts the per-step reward into ``keys.REWARD_PRED [B, T, 1]``, hidden
    256 unless given (InterSAD-R). ``embed_dim`` must match the encoder's.
    """
    H, d = _sizes(body, hidden, embed_dim)
    if target == "trajectory":
        out_dim, default_key = obs_dim + action_dim, keys.RECONSTRUCTION
    elif target == "reward":
        out_dim, default_key = 1, keys.REWARD_PRED
        H = REWARD_HIDDEN if hidden is None else hidden
    else:
        raise ValueError(f"target must be 'trajectory' or 'reward', got {target!r}")
    seq = _sequence_model(model, d, out_dim, H, horizon, **kw)
    return TensorDictModule(seq, in_keys=[in_key], out_keys=[default_key if out_key is None else out_key])
