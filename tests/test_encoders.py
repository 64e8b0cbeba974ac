"""Encoders/decoders: shapes on [B, T], registry swap, per-body sizes, the observation normaliser."""

import pytest
import torch
from tensordict import TensorDict

from components import registry
from components.encoders import BODY_SIZES, GRUSeq, LSTMSeq, MLPSeq, make_decoder, make_encoder
from components.registry import ENCODERS, build
from intersad import keys

B, T, OBS, ACT = 6, 5, 4, 2


def batch(seed=0):
    g = torch.Generator().manual_seed(seed)
    return TensorDict(
        {
            keys.OBS: torch.randn(B, T, OBS, generator=g) * torch.tensor([1.0, 1.0, 10.0, 0.1]),
            keys.ACTION: torch.rand(B, T, ACT, generator=g) * 2 - 1,
            (keys.NEXT, keys.REWARD): torch.randn(B, T, 1, generator=g),
        },
        batch_size=[B, T],
    )


@pytest.mark.parametrize("name", sorted(ENCODERS))
def test_every_registered_model_encodes_and_decodes(name):
    encoder = make_encoder(ENCODERS[name], OBS, ACT, horizon=T, embed_dim=3, hidden=8)
    decoder = make_decoder(ENCODERS[name], OBS, ACT, horizon=T, embed_dim=3, hidden=8)
    reward_decoder = make_decoder(ENCODERS[name], OBS, ACT, target="reward", horizon=T, embed_dim=3, hidden=8)
    td = reward_decoder(decoder(encoder(batch())))
    assert td[keys.EMBEDDING].shape == (B, T, 3)
    assert td[keys.RECONSTRUCTION].shape == (B, T, OBS + ACT)
    assert td[keys.REWARD_PRED].shape == (B, T, 1)
    assert encoder.in_keys == [keys.OBS, keys.ACTION] and encoder.out_keys == [keys.EMBEDDING]


def test_paper_sizes_per_body_and_reward_width():
    for body, (H, d) in BODY_SIZES.items():
        encoder = make_encoder(LSTMSeq, OBS, ACT, body=body)
        assert encoder.module.seq.rnn.hidden_size == H
        assert encoder(batch())[keys.EMBEDDING].shape[-1] == d
    assert make_decoder(LSTMSeq, OBS, ACT, target="reward").module.rnn.hidden_size == 256
    assert make_encoder(LSTMSeq, OBS, ACT, body="walker", hidden=7).module.seq.rnn.hidden_size == 7


def test_unknown_names_are_refused_with_the_registry():
    with pytest.raises(KeyError, match="lstm"):
        build("encoder", "tcn", obs_dim=OBS, action_dim=ACT)
    with pytest.raises(TypeError, match="LSTMSeq"):
        make_encoder("lstm", OBS, ACT)  # the framework takes classes; names are the registry's
    assert build("encoder", {"name": "mlp", "depth": 3}, obs_dim=OBS, action_dim=ACT, horizon=4) is not None
    assert "deep" in registry.rule("encoder")({"name": "mlp", "deep": 3})
    with pytest.raises(KeyError, match="cheetah"):
        make_encoder(LSTMSeq, OBS, ACT, body="octopus")
    with pytest.raises(ValueError, match="horizon"):
        make_encoder(MLPSeq, OBS, ACT)


def test_sequence_models_accept_any_leading_batch_shape():
    encoder = make_encoder(LSTMSeq, OBS, ACT)
    td = batch()
    full = encoder(td.clone())[keys.EMBEDDING]
    single = encoder(td[2].clone())[keys.EMBEDDING]  # one [T] trajectory, as stored in the buffer
    torch.testing.assert_close(single, full[2])


def test_normalizer_fits_observations_and_keeps_action_gradient():
    encoder = make_encoder(LSTMSeq, OBS, ACT)
    td = batch()
    before = encoder(td.clone())[keys.EMBEDDING]
    encoder.fit_normalizer(td)
    normalized = encoder.normalizer(td[keys.OBS])
    torch.testing.assert_close(normalized.mean((0, 1)), torch.zeros(OBS), atol=1e-5, rtol=0)
    torch.testing.assert_close(normalized.std((0, 1), unbiased=False), torch.ones(OBS), atol=1e-4, rtol=0)
    assert not torch.allclose(before, encoder(td.clone())[keys.EMBEDDING])
    assert "module.normalizer.scale" in encoder.state_dict()

    action = td[keys.ACTION].clone().requires_grad_(True)
    encoder(TensorDict({keys.OBS: td[keys.OBS], keys.ACTION: action}, [B, T]))[keys.EMBEDDING].sum().backward()
    assert action.grad is not None and action.grad.abs().sum() > 0
    assert not any(b.requires_grad for b in encoder.normalizer.buffers())
    assert list(encoder.normalizer.parameters()) == []  # fixed: no optimizer can move it


def test_constant_observation_dims_stay_unscaled():
    encoder = make_encoder(GRUSeq, OBS, ACT)
    td = batch()
    td[keys.OBS][..., 0] = 3.0
    encoder.fit_normalizer(td)
    assert encoder.normalizer.scale[0] == 1.0 and encoder.normalizer.loc[0] == 3.0


def test_authors_init_scale_option():
    encoder = make_encoder(LSTMSeq, OBS, ACT, init_scale=1e-3)
    assert encoder.module.seq.input_layer.weight.abs().max() <= 1e-3
    assert encoder.module.seq.output_layer.bias.abs().max() == 0
