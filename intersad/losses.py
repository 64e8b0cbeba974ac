"""InterSAD's losses as torchrl ``LossModule``s: SEN for the policy, supervised losses for the model.

``SENLoss`` (System Embedding Neutralization) trains the probing policy; ``ReconstructionLoss``
(InterSAD-T) and ``RewardPredictionLoss`` (InterSAD-R) train the encoder-decoder. Each declares
``in_keys`` and checks at construction that the modules it chains fit each other, naming the
missing key. A loss returns a TensorDict of scalars: the differentiable ``loss_*`` entries and
detached metrics. Losses must never read the ``keys.SYSTEM`` sub-tree (labels, system index):
a module that declares such an input is refused.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from tensordict import TensorDict, TensorDictBase, TensorDictParams
from tensordict.nn import TensorDictModule
from tensordict.utils import unravel_key, unravel_key_list
from torchrl.objectives import LossModule

from intersad import keys

SEN_FORMS = ("norm", "variance", "relative")


def _keys(module) -> tuple[list, list]:
    return unravel_key_list(list(module.in_keys)), unravel_key_list(list(module.out_keys))


def _require(key, available, message: str) -> None:
    if unravel_key(key) not in available:
        raise KeyError(f"{message}: missing key {key!r} (available: {available})")


def _refuse_system_keys(module, name: str) -> None:
    for key in unravel_key_list(list(module.in_keys)):
        if isinstance(key, tuple) and key[0] == keys.SYSTEM:
            raise ValueError(f"{name} reads {key!r}: the {keys.SYSTEM!r} sub-tree is for evaluation only")


def _systems_dim(tensordict: TensorDictBase) -> int:
    """The batch dim of the B systems: 0 in a ``[B, T]`` batch, 1 in a population's ``[K, B, T]``."""
    return max(tensordict.batch_dims - 2, 0)


def _check_present(tensordict: TensorDictBase, needed, loss_name: str) -> None:
    missing = [k for k in needed if k not in tensordict.keys(include_nested=True)]
    if missing:
        raise KeyError(f"{loss_name}: input tensordict lacks {missing}")


class SENLoss(LossModule):
    """System Embedding Neutralization: the spread of the systems' embeddings around their mean.

    Forward on a batch of collected trajectories ``[B, T]`` (systems on dim 0):

    1. take the policy's inputs (the observed states s_t) **detached**: states returned by the
       simulator carry no gradient, exactly as in the paper and the authors' code, so SEN's
       gradient does not account for how an action changes later states;
    2. recompute a_t = policy(s_t), with gradient to the policy's parameters, and write them into
       the embedder's input in place of the collected actions (for a deterministic policy they
       are the same values);
    3. embed with the embedder's parameters **detached** (SEN never trains the embedder) and
       measure the spread of u_i, the embedding flattened per system.

    Forms (u_c = mean_i u_i):

    - ``"norm"`` (paper, Eq. 3): ``mean_i ||u_i - u_c||_2``. The paper sums over i; the mean over
      the B systems only rescales the gradient by 1/B and keeps it independent of the batch size.
    - ``"variance"`` (the authors' code, default, the form behind the paper's numbers): the
      population batch variance of the embedding, averaged over time and dimensions, i.e.
      ``mean_i ||u_i - u_c||_2^2 / D``.
    - ``"relative"`` (not in the paper; for ``embedding_key=keys.REWARD_PRED``): the variance of
      each coordinate relative to its squared mean, ``mean_d (var_i(u_id) + floor) / (u_cd^2 + eps)``,
      averaged over the D coordinates (time steps). The variance forms have a degenerate
      minimum where no system responds at all (every user gets 0 clicks: zero spread, but a
      faked click fewer leaves no trace). At ``relative_floor=0`` the relative form keeps it at
      steps nobody responds to (0 / eps = 0); ``relative_floor=eps`` scores such a step 1, as
      much as a response whose spread equals its mean. (On the synthetic users the floor kept
      the first pages from going to 0 clicks; VirtualTaobao and the robots keep 0, the form their
      figures of docs/figures.md were measured with.)

    Output: ``keys.LOSS_SEN`` (differentiable scalar) and ``"embedding_spread"`` =
    ``mean_i ||u_i - u_c||_2^2`` (detached, the same quantity whatever the form, for logging).

    A batch with more leading dims (``[K, B, T]``: a population's members, ``intersad.stacking``)
    gives one loss per leading index, each over its own B systems.

    ``embedder`` is any module reading the action and writing ``embedding_key``: the encoder
    alone, or ``TensorDictSequential(encoder, reward_decoder)`` with
    ``embedding_key=keys.REWARD_PRED`` for SEN on the predicted reward (InterSAD-R as coded by
    its authors). Optimise the policy's parameters only (``policy.parameters()``).
    """

    policy: TensorDictModule
    policy_params: TensorDictParams
    target_policy_params: TensorDictParams
    embedder: TensorDictModule
    embedder_params: TensorDictParams
    target_embedder_params: TensorDictParams
    member_batched = True  # intersad.stacking: the systems are dim -2 of the batch, members lead

    def __init__(self, policy, embedder, *, form: str = "variance", embedding_key=keys.EMBEDDING,
                 action_key=keys.ACTION, relative_eps: float = 1e-2, relative_floor: float = 0.0):
        super().__init__()
        if form not in SEN_FORMS:
            raise ValueError(f"form must be one of {SEN_FORMS}, got {form!r}")
        policy_in, policy_out = _keys(policy)
        embedder_in, embedder_out = _keys(embedder)
        _require(action_key, policy_out, "SENLoss: the policy must write the action")
        _require(action_key, embedder_in, "SENLoss: the embedder must read the action (SEN's only gradient path)")
        _require(embedding_key, embedder_out, "SENLoss: the embedder must write the embedding")
        _refuse_system_keys(policy, "policy")
        _refuse_system_keys(embedder, "embedder")
        if not relative_eps > 0:
            raise ValueError(f"relative_eps must be > 0, got {relative_eps!r}")
        if not relative_floor >= 0:
            raise ValueError(f"relative_floor must be >= 0, got {relative_floor!r}")
        self.form = form
        self.relative_eps = float(relative_eps)
        self.relative_floor = float(relative_floor)
        self.embedding_key = unravel_key(embedding_key)
        self.convert_to_functional(policy, "policy")
        self.convert_to_functional(embedder, "embedder", compare_against=list(policy.parameters()))
        # collected inputs: what the policy reads, and what the embedder reads besides the policy's outputs
        self.in_keys = list(dict.fromkeys(policy_in + [k for k in embedder_in if k not in policy_out]))
        self.out_keys = [keys.LOSS_SEN, "embedding_spread"]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        _check_present(tensordict, self.in_keys, type(self).__name__)
        systems = _systems_dim(tensordict)
        if tensordict.batch_size[systems] < 2:
            raise ValueError(f"SENLoss needs at least 2 systems on dim {systems}, got batch "
                             f"{tuple(tensordict.batch_size)}")
        td = tensordict.select(*self.in_keys).detach()
        with self.policy_params.to_module(self.policy, preserve_module_state=False):
            td = self.policy(td)
        with self.embedder_params.detach().to_module(self.embedder, preserve_module_state=False):
            td = self.embedder(td)
        u = td.get(self.embedding_key).flatten(systems + 1)  # [..., B, D]
        deviation = u - u.mean(systems, keepdim=True)
        if self.form == "norm":
            loss = torch.linalg.vector_norm(deviation, dim=-1).mean(-1)
        elif self.form == "relative":
            numerator = deviation.pow(2).mean(systems) + self.relative_floor
            loss = (numerator / (u.mean(systems).pow(2) + self.relative_eps)).mean(-1)
        else:
            loss = deviation.pow(2).flatten(systems).mean(-1)
        spread = deviation.detach().pow(2).sum(-1).mean(-1)
        return TensorDict({keys.LOSS_SEN: loss, "embedding_spread": spread}, batch_size=[])


class _EncoderDecoderLoss(LossModule):
    """MSE between a decoder output and a target read from the data; trains encoder and decoder.

    On a batch ``[B, T]`` one loss; with more leading dims (a population's ``[K, B, T]``), one per
    leading index.
    """

    encoder: TensorDictModule
    encoder_params: TensorDictParams
    target_encoder_params: TensorDictParams
    decoder: TensorDictModule
    decoder_params: TensorDictParams
    target_decoder_params: TensorDictParams

    prediction_key = None
    loss_key = None
    member_batched = True  # intersad.stacking

    def __init__(self, encoder, decoder, target_keys):
        super().__init__()
        name = type(self).__name__
        encoder_in, encoder_out = _keys(encoder)
        decoder_in, decoder_out = _keys(decoder)
        for key in decoder_in:
            _require(key, encoder_out, f"{name}: the decoder reads what the encoder writes")
        _require(self.prediction_key, decoder_out, f"{name}: the decoder must write its prediction")
        _refuse_system_keys(encoder, "encoder")
        _refuse_system_keys(decoder, "decoder")
        self.convert_to_functional(encoder, "encoder")
        self.convert_to_functional(decoder, "decoder")
        self.target_keys = unravel_key_list(list(target_keys))
        self.in_keys = list(dict.fromkeys(encoder_in + self.target_keys))
        self.out_keys = [self.loss_key]

    def _target(self, td: TensorDictBase) -> torch.Tensor:
        raise NotImplementedError

    def _error(self, prediction: torch.Tensor, target: torch.Tensor, systems: int) -> torch.Tensor:
        if systems == 0:  # one batch: torch's own MSE, the floats the figures were measured with
            return F.mse_loss(prediction, target)
        return (prediction - target).pow(2).flatten(systems).mean(-1)  # one per leading index

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        _check_present(tensordict, self.in_keys, type(self).__name__)
        td = tensordict.select(*self.in_keys)
        # the error inside the encoder's parameters: a normalised error reads its normaliser's scale, which
        # in a population's copy (intersad.stacking) is there only while they are in place
        with self.encoder_params.to_module(self.encoder, preserve_module_state=False):
            td = self.encoder(td)
            with self.decoder_params.to_module(self.decoder, preserve_module_state=False):
                td = self.decoder(td)
            prediction, target = td.get(self.prediction_key), self._target(td)
            if prediction.shape != target.shape:
                raise ValueError(
                    f"{type(self).__name__}: prediction {self.prediction_key!r} has shape "
                    f"{tuple(prediction.shape)}, target has shape {tuple(target.shape)}"
                )
            error = self._error(prediction, target.detach(), _systems_dim(tensordict))
        return TensorDict({self.loss_key: error}, batch_size=[])


class ReconstructionLoss(_EncoderDecoderLoss):
    """InterSAD-T: MSE between ``keys.RECONSTRUCTION`` and cat(observation, action) -> ``LOSS_RECONSTRUCTION``.

    ``normalized=True`` measures the error in the encoder's normalised observation coordinates
    (divides the observation part by ``encoder.normalizer.scale``), so fast velocities do not
    dominate the loss; the decoder still outputs raw values. Default: raw MSE, as the paper.
    """

    prediction_key = keys.RECONSTRUCTION
    loss_key = keys.LOSS_RECONSTRUCTION

    def __init__(self, encoder, decoder, *, normalized: bool = False):
        super().__init__(encoder, decoder, target_keys=[keys.OBS, keys.ACTION])
        if normalized and not isinstance(getattr(encoder, "normalizer", None), torch.nn.Module):
            raise ValueError("ReconstructionLoss(normalized=True) needs an encoder with a `normalizer` "
                             "(see components.encoders)")
        self.normalized = normalized

    def _target(self, td):
        return torch.cat([td.get(keys.OBS), td.get(keys.ACTION)], dim=-1)

    def _error(self, prediction, target, systems):
        if not self.normalized:
            return super()._error(prediction, target, systems)
        obs_scale = self.encoder.normalizer.scale  # [obs_dim]; a population's [K, obs_dim]
        ones = obs_scale.new_ones(*obs_scale.shape[:-1], target.shape[-1] - obs_scale.shape[-1])
        scale = torch.cat([obs_scale, ones], -1)
        scale = scale.reshape(*scale.shape[:-1], *(1,) * (target.dim() - scale.dim()), scale.shape[-1])
        return super()._error(prediction / scale, target / scale, systems)


class RewardPredictionLoss(_EncoderDecoderLoss):
    """InterSAD-R: MSE between ``keys.REWARD_PRED [B, T, 1]`` and ``("next", keys.REWARD)`` -> ``LOSS_REWARD``."""

    prediction_key = keys.REWARD_PRED
    loss_key = keys.LOSS_REWARD

    def __init__(self, encoder, decoder):
        super().__init__(encoder, decoder, target_keys=[(keys.NEXT, keys.REWARD)])

    def _target(self, td):
        return td.get((keys.NEXT, keys.REWARD))
