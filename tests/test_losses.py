"""SEN and the encoder-decoder losses; the probing policies they train or replace."""

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictSequential

from components.encoders import GRUSeq, LSTMSeq, make_decoder, make_encoder
from components.policies import make_policy
from components.registry import ENCODERS
from intersad import keys
from intersad.losses import ReconstructionLoss, RewardPredictionLoss, SENLoss
from intersad.probes import PerSystemRandom, SharedRandomSequence
from intersad.systems_env import SystemsEnv

B, T, OBS, ACT = 8, 5, 3, 2


class LinearFleet(SystemsEnv):
    """Toy fleet: x' = 0.9 x + g_i [a, a_0]; systems differ by their gain g_i."""

    def __init__(self, gains, **kw):
        self.gains = torch.as_tensor(gains, dtype=torch.float32)
        super().__init__(labels=self.gains != 1.0, obs_dim=OBS, action_dim=ACT, **kw)
        self._x = torch.zeros(self.num_probe, OBS)  # per probing slot
        self._g = torch.ones(self.num_probe)

    def _reset_systems(self, system_index, slots):
        self._x[slots] = 0.1 * (system_index[:, None].float() + 1)  # distinct start states
        self._g[slots] = self.gains[system_index]
        return self._x[slots]

    def _step_systems(self, action):
        self._x = 0.9 * self._x + self._g[:, None] * torch.cat([action, action[:, :1]], -1)
        return self._x.clone(), self._x.sum(-1), torch.zeros(self.num_probe, dtype=torch.bool)


def collected(seed=0):
    """A [B, T] batch shaped like a fleet rollout (observations, actions, rewards, system info)."""
    g = torch.Generator().manual_seed(seed)
    return TensorDict(
        {
            keys.OBS: torch.randn(B, T, OBS, generator=g),
            keys.ACTION: torch.rand(B, T, ACT, generator=g) * 2 - 1,
            keys.STEP_COUNT: torch.arange(T).expand(B, T).unsqueeze(-1),
            (keys.NEXT, keys.REWARD): torch.randn(B, T, 1, generator=g),
            keys.LABEL: torch.zeros(B, T, dtype=torch.bool),
        },
        batch_size=[B, T],
    )


def small_policy(seed=0):
    torch.manual_seed(seed)
    return make_policy(OBS, ACT, hidden=(16, 16), head_init_scale=0.3)


# ---------------------------------------------------------------------- policies
def test_policy_is_bounded_and_starts_near_the_middle():
    policy = make_policy(OBS, ACT, action_low=torch.tensor([0.0, -2.0]), action_high=torch.tensor([1.0, 2.0]))
    assert policy.in_keys == [keys.OBS] and policy.out_keys == [keys.ACTION]
    action = policy(collected())[keys.ACTION]
    assert action.shape == (B, T, ACT)
    assert (action[..., 0] >= 0).all() and (action[..., 0] <= 1).all()
    torch.testing.assert_close(action.mean((0, 1)), torch.tensor([0.5, 0.0]), atol=0.05, rtol=0)


def test_random_probes_in_a_fleet_rollout():
    env = LinearFleet([1.0] * 5 + [1.5], horizon=T)
    shared = SharedRandomSequence(T, ACT, seed=3)
    td = env.rollout(T, shared, break_when_any_done=False)
    # STEP_COUNT in the policy's input is the count before the step: step t plays actions[t]
    torch.testing.assert_close(td[keys.ACTION], shared.actions.expand(6, T, ACT))
    with pytest.raises(IndexError, match="step_count"):
        shared(TensorDict({keys.STEP_COUNT: torch.full((2, 1), T)}, [2]))

    a = env.rollout(T, PerSystemRandom(ACT, seed=3), break_when_any_done=False)[keys.ACTION]
    b = env.rollout(T, PerSystemRandom(ACT, seed=3), break_when_any_done=False)[keys.ACTION]
    torch.testing.assert_close(a, b)  # seeded
    assert (a[0] != a[1]).all() and (a[:, 0] != a[:, 1]).all()  # independent per system and step
    assert a.min() >= -1 and a.max() <= 1


# ---------------------------------------------------------------------- SEN
@pytest.mark.parametrize("form", ["norm", "variance", "relative"])
def test_sen_gradient_reaches_only_the_policy(form):
    policy, encoder = small_policy(), make_encoder(LSTMSeq, OBS, ACT, hidden=8, embed_dim=4)
    td = collected()
    obs = td[keys.OBS].clone().requires_grad_(True)  # a state that *could* carry gradient
    td[keys.OBS] = obs
    out = SENLoss(policy, encoder, form=form)(td)
    out[keys.LOSS_SEN].backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in policy.parameters())
    assert all(p.grad is None for p in encoder.parameters())
    assert obs.grad is None  # simulator states carry no gradient
    assert not out["embedding_spread"].requires_grad and out["embedding_spread"] > 0


def test_sen_forms_match_their_definitions():
    policy, encoder = small_policy(), make_encoder(GRUSeq, OBS, ACT, hidden=8, embed_dim=4)
    td = collected()
    u = encoder(policy(td.select(keys.OBS)))[keys.EMBEDDING].detach().reshape(B, -1)
    deviation = u - u.mean(0)
    norm = SENLoss(policy, encoder, form="norm")(td)
    variance = SENLoss(policy, encoder, form="variance")(td)
    torch.testing.assert_close(norm[keys.LOSS_SEN].detach(), deviation.norm(dim=1).mean())
    torch.testing.assert_close(variance[keys.LOSS_SEN].detach(), u.var(0, unbiased=False).mean())
    torch.testing.assert_close(norm["embedding_spread"], deviation.pow(2).sum(1).mean())
    relative = SENLoss(policy, encoder, form="relative", relative_eps=0.5)(td)
    expected = (u.var(0, unbiased=False) / (u.mean(0).pow(2) + 0.5)).mean()
    torch.testing.assert_close(relative[keys.LOSS_SEN].detach(), expected)
    floored = SENLoss(policy, encoder, form="relative", relative_eps=0.5, relative_floor=0.2)(td)
    expected = ((u.var(0, unbiased=False) + 0.2) / (u.mean(0).pow(2) + 0.5)).mean()
    torch.testing.assert_close(floored[keys.LOSS_SEN].detach(), expected)


def test_sen_relative_with_a_floor_has_no_minimum_where_nobody_responds():
    """Every user at 0 clicks spreads nothing, yet hides a faked click fewer: with relative_floor = eps
    the relative form must score it as badly as a response whose spread equals its mean, and a
    common non-zero one best; without the floor it is a minimum."""
    def constant(reward):  # an embedder whose predicted reward reads the action but ignores it
        return TensorDictModule(lambda a: a[..., :1] * 0 + reward, in_keys=[keys.ACTION], out_keys=[keys.REWARD_PRED])

    def relative(embedder, floor=1e-2):
        return SENLoss(small_policy(), embedder, form="relative", embedding_key=keys.REWARD_PRED,
                       relative_floor=floor)(td)[keys.LOSS_SEN]

    td = collected()
    sen = {r: relative(constant(r)) for r in (0.0, 2.0)}
    torch.testing.assert_close(sen[0.0], torch.tensor(1.0))
    assert sen[2.0] < 0.01
    spread = TensorDictModule(lambda a: a[..., :1] * 0 + torch.arange(B).view(B, 1, 1) % 2 * 2.0,
                              in_keys=[keys.ACTION], out_keys=[keys.REWARD_PRED])  # half at 0, half at 2
    assert relative(spread) > sen[2.0]
    assert relative(constant(0.0), floor=0.0) == 0  # the degenerate minimum the floor removes
    with pytest.raises(ValueError, match="relative_floor"):
        SENLoss(small_policy(), constant(0.0), form="relative", embedding_key=keys.REWARD_PRED, relative_floor=-1.0)


def test_sen_relative_eps_must_be_positive():
    policy, encoder = small_policy(), make_encoder(GRUSeq, OBS, ACT, hidden=8, embed_dim=4)
    with pytest.raises(ValueError, match="relative_eps"):
        SENLoss(policy, encoder, form="relative", relative_eps=0.0)


@pytest.mark.parametrize("form", ["norm", "variance"])
def test_sen_decreases_on_a_toy_problem(form):
    policy, encoder = small_policy(1), make_encoder(LSTMSeq, OBS, ACT, hidden=8, embed_dim=4)
    loss = SENLoss(policy, encoder, form=form)
    optim = torch.optim.Adam(policy.parameters(), lr=1e-2)
    encoder_before = [p.clone() for p in encoder.parameters()]
    td = collected()
    values = []
    for _ in range(15):
        value = loss(td)[keys.LOSS_SEN]
        values.append(value.item())
        optim.zero_grad()
        value.backward()
        optim.step()
    assert values[-1] < 0.7 * values[0]
    assert all(torch.equal(a, b) for a, b in zip(encoder_before, encoder.parameters()))


def test_sen_on_the_predicted_reward():
    policy = small_policy()
    encoder = make_encoder(LSTMSeq, OBS, ACT, hidden=8, embed_dim=4)
    reward_decoder = make_decoder(LSTMSeq, OBS, ACT, target="reward", hidden=8, embed_dim=4)
    embedder = TensorDictSequential(encoder, reward_decoder)
    loss = SENLoss(policy, embedder, embedding_key=keys.REWARD_PRED)
    loss(collected())[keys.LOSS_SEN].backward()
    assert all(p.grad is not None for p in policy.parameters())
    assert all(p.grad is None for p in embedder.parameters())


def test_sen_sees_the_fitted_normalizer():
    policy, encoder = small_policy(), make_encoder(LSTMSeq, OBS, ACT, hidden=8, embed_dim=4)
    loss, td = SENLoss(policy, encoder), collected()
    before = loss(td)[keys.LOSS_SEN].item()
    td_scaled = td.clone()
    td_scaled[keys.OBS] = td[keys.OBS] * 100
    encoder.fit_normalizer(td_scaled)
    assert loss(td)[keys.LOSS_SEN].item() != before


# ---------------------------------------------------------------------- encoder-decoder losses
def test_reconstruction_loss_trains():
    encoder = make_encoder(LSTMSeq, OBS, ACT, hidden=16, embed_dim=6)
    decoder = make_decoder(LSTMSeq, OBS, ACT, hidden=16, embed_dim=6)
    loss = ReconstructionLoss(encoder, decoder)
    assert set(loss.in_keys) == {keys.OBS, keys.ACTION}
    optim = torch.optim.Adam([*encoder.parameters(), *decoder.parameters()], lr=1e-2)
    td = collected()
    values = []
    for _ in range(60):
        value = loss(td)[keys.LOSS_RECONSTRUCTION]
        values.append(value.item())
        optim.zero_grad()
        value.backward()
        optim.step()
    assert values[-1] < 0.6 * values[0]


def test_normalized_reconstruction_weights_observations_by_their_scale():
    encoder = make_encoder(LSTMSeq, OBS, ACT, hidden=8, embed_dim=4)
    decoder = make_decoder(LSTMSeq, OBS, ACT, hidden=8, embed_dim=4)
    td = collected()
    raw = ReconstructionLoss(encoder, decoder)(td)[keys.LOSS_RECONSTRUCTION]
    normalized = ReconstructionLoss(encoder, decoder, normalized=True)
    torch.testing.assert_close(normalized(td)[keys.LOSS_RECONSTRUCTION], raw)  # unfitted: identity
    td[keys.OBS] = td[keys.OBS] * 50
    encoder.fit_normalizer(td)
    plain = ReconstructionLoss(encoder, decoder)(td)[keys.LOSS_RECONSTRUCTION]
    assert normalized(td)[keys.LOSS_RECONSTRUCTION] < plain / 10


def test_reward_prediction_loss_trains():
    encoder = make_encoder(GRUSeq, OBS, ACT, hidden=16, embed_dim=6)
    decoder = make_decoder(GRUSeq, OBS, ACT, target="reward", hidden=16, embed_dim=6)
    loss = RewardPredictionLoss(encoder, decoder)
    assert (keys.NEXT, keys.REWARD) in loss.in_keys
    optim = torch.optim.Adam([*encoder.parameters(), *decoder.parameters()], lr=1e-2)
    td = collected()
    first = loss(td)[keys.LOSS_REWARD].item()
    for _ in range(40):
        value = loss(td)[keys.LOSS_REWARD]
        optim.zero_grad()
        value.backward()
        optim.step()
    assert value.item() < 0.8 * first


@pytest.mark.parametrize("name", sorted(ENCODERS))
def test_swapping_the_encoder_is_one_argument(name):
    encoder = make_encoder(ENCODERS[name], OBS, ACT, horizon=T, hidden=8, embed_dim=4)
    decoder = make_decoder(ENCODERS[name], OBS, ACT, horizon=T, hidden=8, embed_dim=4)
    td = collected()
    assert torch.isfinite(ReconstructionLoss(encoder, decoder)(td)[keys.LOSS_RECONSTRUCTION])
    SENLoss(small_policy(), encoder)(td)[keys.LOSS_SEN].backward()
    assert all(p.grad is None for p in encoder.parameters())


# ---------------------------------------------------------------------- key checks
def test_key_mismatches_name_the_key():
    policy = small_policy()
    encoder = make_encoder(LSTMSeq, OBS, ACT, hidden=8, embed_dim=4)
    decoder = make_decoder(LSTMSeq, OBS, ACT, hidden=8, embed_dim=4)
    obs_only = TensorDictModule(torch.nn.Linear(OBS, 4), in_keys=[keys.OBS], out_keys=[keys.EMBEDDING])
    with pytest.raises(KeyError, match="'action'"):
        SENLoss(policy, obs_only)
    with pytest.raises(KeyError, match="'reward_pred'"):
        SENLoss(policy, encoder, embedding_key=keys.REWARD_PRED)
    other_encoder = make_encoder(LSTMSeq, OBS, ACT, hidden=8, embed_dim=4, out_key="latent")
    with pytest.raises(KeyError, match="'embedding'"):
        ReconstructionLoss(other_encoder, decoder)
    with pytest.raises(KeyError, match="'reconstruction'"):
        ReconstructionLoss(encoder, make_decoder(LSTMSeq, OBS, ACT, target="reward", hidden=8, embed_dim=4))
    with pytest.raises(KeyError, match="'observation'"):
        SENLoss(policy, encoder)(collected().exclude(keys.OBS))
    with pytest.raises(KeyError, match="reward"):
        RewardPredictionLoss(encoder, make_decoder(LSTMSeq, OBS, ACT, target="reward", hidden=8, embed_dim=4))(
            collected().exclude((keys.NEXT, keys.REWARD))
        )
    with pytest.raises(ValueError, match="form"):
        SENLoss(policy, encoder, form="pairwise")


def test_losses_refuse_modules_that_read_labels():
    cheat = TensorDictModule(lambda o, a, y: torch.cat([o, a, y.float().unsqueeze(-1)], -1),
                             in_keys=[keys.OBS, keys.ACTION, keys.LABEL], out_keys=[keys.EMBEDDING])
    with pytest.raises(ValueError, match="label"):
        SENLoss(small_policy(), cheat)


def test_loss_parameters_are_the_modules_own_and_restore_from_a_state_dict():
    encoder, decoder = (make(LSTMSeq, OBS, ACT, hidden=8, embed_dim=4) for make in (make_encoder, make_decoder))
    loss = ReconstructionLoss(encoder, decoder)
    # an optimizer over loss.parameters() moves the very encoder and decoder the recipe holds
    assert {id(p) for p in loss.parameters()} == {id(p) for p in [*encoder.parameters(), *decoder.parameters()]}
    encoder.fit_normalizer(collected())
    fresh = make_encoder(LSTMSeq, OBS, ACT, hidden=8, embed_dim=4)
    ReconstructionLoss(fresh, make_decoder(LSTMSeq, OBS, ACT, hidden=8, embed_dim=4)).load_state_dict(loss.state_dict())
    for a, b in zip(encoder.state_dict().values(), fresh.state_dict().values()):
        torch.testing.assert_close(a, b)


# ---------------------------------------------------------------------- SEN and reconstruction: small exact cases
def _identity_probe(dim):
    """A policy a = s (identity weights) and an embedder u = a: SEN then measures the spread of the states."""
    linear = torch.nn.Linear(dim, dim)
    with torch.no_grad():
        linear.weight.copy_(torch.eye(dim))
        linear.bias.zero_()
    policy = TensorDictModule(linear, in_keys=[keys.OBS], out_keys=[keys.ACTION])
    embedder = TensorDictModule(torch.nn.Identity(), in_keys=[keys.ACTION], out_keys=[keys.EMBEDDING])
    return policy, embedder


def test_sen_forms_on_a_known_batch():
    """u_0 = 0, u_1 = (3, 0, 0, 4) (two systems, T = 2, D = 4): centroid (1.5, 0, 0, 2), distances 2.5."""
    obs = torch.tensor([[[0.0, 0.0], [0.0, 0.0]], [[3.0, 0.0], [0.0, 4.0]]])
    td = TensorDict({keys.OBS: obs}, batch_size=[2, 2])
    policy, embedder = _identity_probe(2)
    norm, variance = (SENLoss(policy, embedder, form=form)(td) for form in ("norm", "variance"))
    assert norm[keys.LOSS_SEN].item() == pytest.approx(2.5)  # mean_i ||u_i - u_c||
    assert variance[keys.LOSS_SEN].item() == pytest.approx(6.25 / 4)  # mean_i ||u_i - u_c||^2 / D
    for out in (norm, variance):
        assert out["embedding_spread"].item() == pytest.approx(6.25)
    same = TensorDict({keys.OBS: obs[[1, 1]]}, batch_size=[2, 2])  # identical systems: no spread, still >= 0
    assert SENLoss(policy, embedder, form="norm")(same)["embedding_spread"].item() == 0.0


def test_sen_needs_two_systems():
    policy, encoder = small_policy(), make_encoder(GRUSeq, OBS, ACT, hidden=8, embed_dim=4)
    loss = SENLoss(policy, encoder)
    with pytest.raises(ValueError, match="at least 2 systems"):
        loss(collected()[:1])
    assert torch.isfinite(loss(collected()[:2])[keys.LOSS_SEN])


def test_sen_default_relative_eps_is_one_hundredth():
    policy, encoder = small_policy(), make_encoder(GRUSeq, OBS, ACT, hidden=8, embed_dim=4)
    td = collected()
    default = SENLoss(policy, encoder, form="relative")(td)[keys.LOSS_SEN]
    torch.testing.assert_close(default, SENLoss(policy, encoder, form="relative", relative_eps=1e-2)(td)[keys.LOSS_SEN])


def test_sen_inputs_are_the_policys_and_the_embedders_other_inputs():
    """The collected action is recomputed, so SEN needs none; an embedder's other inputs are read from the data."""
    policy = small_policy()
    step_aware = TensorDictModule(lambda a, t: torch.cat([a, t.float()], -1), in_keys=[keys.ACTION, keys.STEP_COUNT],
                                  out_keys=[keys.EMBEDDING])
    loss = SENLoss(policy, step_aware)
    assert set(loss.in_keys) == {keys.OBS, keys.STEP_COUNT}
    td = collected()
    torch.testing.assert_close(loss(td.exclude(keys.ACTION)), loss(td))


def test_sen_graph_reaches_the_policys_parameters_only():
    """Every leaf SEN's backward would accumulate a gradient into is a policy parameter."""
    policy, encoder = small_policy(), make_encoder(LSTMSeq, OBS, ACT, hidden=8, embed_dim=4)
    loss = SENLoss(policy, encoder)(collected())[keys.LOSS_SEN]
    leaves, seen, stack = set(), set(), [loss.grad_fn]
    while stack:
        node = stack.pop()
        if node is None or node in seen:
            continue
        seen.add(node)
        if hasattr(node, "variable"):  # an AccumulateGrad node
            leaves.add(id(node.variable))
        stack.extend(next_fn for next_fn, _ in node.next_functions)
    assert leaves == {id(p) for p in policy.parameters()}


def test_losses_accept_nested_keys_outside_the_system_tree():
    next_obs = TensorDictModule(lambda a, s: torch.cat([a, s], -1), in_keys=[keys.ACTION, (keys.NEXT, keys.OBS)],
                                out_keys=[keys.EMBEDDING])
    td = collected()
    td[keys.NEXT, keys.OBS] = torch.randn(B, T, OBS)
    assert torch.isfinite(SENLoss(small_policy(), next_obs)(td)[keys.LOSS_SEN])


def test_normalized_reconstruction_is_the_mse_in_normalised_coordinates():
    """The observation part of the error is divided by the normaliser's scale, the action part is not
    (a batch whose B and T both differ from OBS + ACT)."""
    encoder = make_encoder(GRUSeq, OBS, ACT, hidden=8, embed_dim=4)
    decoder = make_decoder(GRUSeq, OBS, ACT, hidden=8, embed_dim=4)
    td = collected()[:4, :3]
    td[keys.OBS] = td[keys.OBS] * torch.tensor([1.0, 10.0, 100.0])
    encoder.fit_normalizer(td)
    scale = torch.cat([encoder.normalizer.scale, torch.ones(ACT)])
    assert not torch.allclose(scale, torch.ones(OBS + ACT))
    prediction = decoder(encoder(td.select(keys.OBS, keys.ACTION)))[keys.RECONSTRUCTION]
    target = torch.cat([td[keys.OBS], td[keys.ACTION]], -1)
    expected = ((prediction - target) / scale).pow(2).mean()
    got = ReconstructionLoss(encoder, decoder, normalized=True)(td)[keys.LOSS_RECONSTRUCTION]
    torch.testing.assert_close(got, expected)


@pytest.mark.parametrize("form", ["norm", "variance", "relative"])
def test_each_leading_index_of_a_batch_gets_its_own_loss(form):
    """A population's [K, B, T] batch: member k's losses are those of its [B, T] slice alone."""
    batch = torch.stack([collected(seed) for seed in range(3)])
    encoder = make_encoder(LSTMSeq, OBS, ACT, hidden=8, embed_dim=4)
    encoder.fit_normalizer(batch[0] * 3)
    decoder = make_decoder(LSTMSeq, OBS, ACT, hidden=8, embed_dim=4)
    reward_decoder = make_decoder(LSTMSeq, OBS, ACT, target="reward", hidden=8, embed_dim=4)
    losses = [SENLoss(small_policy(), encoder, form=form, relative_floor=0.1),
              ReconstructionLoss(encoder, decoder), ReconstructionLoss(encoder, decoder, normalized=True),
              RewardPredictionLoss(encoder, reward_decoder)]
    for loss in losses:
        together = loss(batch.clone())
        assert all(v.shape == (3,) for v in together.values())
        for k in range(3):
            alone = loss(batch[k].clone())
            for key, value in alone.items():
                torch.testing.assert_close(together[key][k], value, msg=f"{type(loss).__name__} {key}")
    with pytest.raises(ValueError, match="at least 2 systems on dim 1"):
        losses[0](batch[:, :1].clone())
