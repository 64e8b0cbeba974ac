"""User fleets (VirtualTaobao, synthetic) and the reward anomalies they carry."""

import math
import os
import re
from pathlib import Path

import pytest
import torch
from torchrl.envs.utils import check_env_specs

from components.users import WEIGHTS_ENV_VAR, SyntheticUsersEnv, VirtualTaobaoEnv, make_users, users_env
from components.users.virtualtaobao import SHA1
from intersad import keys
from intersad.reward_anomalies import FakeClicks, RewardBias, RewardScale
from intersad.systems_env import choose_anomalous

REPO = Path(__file__).resolve().parents[1]
VT_DIR = Path(os.environ.get(WEIGHTS_ENV_VAR) or REPO.parent / "shared" / "virtualtaobao")


def _vt_dir() -> Path:
    if not all((VT_DIR / name).is_file() for name in SHA1):
        pytest.skip(f"VirtualTaobao files not found at {VT_DIR} (set {WEIGHTS_ENV_VAR})")
    return VT_DIR


def _random_rollout(env, seed=0):
    gen = torch.Generator().manual_seed(seed)
    td = env.reset()
    out = []
    for _ in range(env.horizon):
        td[keys.ACTION] = torch.rand(env.action_spec.shape, generator=gen) * 2 - 1
        td = env.step(td)
        out.append(td[keys.NEXT].clone())
        td = td[keys.NEXT]
    return torch.stack(out, dim=1)  # [B, T]


def _check_layout(env, traj):
    prof = env.user_profile
    assert prof.shape == (env.num_systems, 88)
    for group, size in zip(prof.split(users_env.GROUP_SIZES, dim=-1), (8, 8, 11, 11, 11, 11, 2, 2, 3, 18, 3)):
        assert group.shape[-1] == size
        assert torch.equal(group.sum(-1), torch.ones(env.num_systems))
    obs = traj[keys.OBS]
    assert obs.shape[-1] == 91 == 88 + 2 + 1
    assert torch.equal(obs[..., :88], prof[traj[keys.SYSTEM_INDEX]])
    clicks, second, page = obs[..., 88], obs[..., 89], obs[..., 90]
    reward = traj[keys.REWARD].squeeze(-1)
    assert torch.equal(clicks, reward)  # no anomaly: the observed clicks are the reward
    assert reward.min() >= 0 and reward.max() <= 10 and torch.equal(reward, reward.round())
    assert second.min() >= 0 and second.max() <= 9
    assert torch.equal(page, torch.arange(1, env.horizon + 1.0).expand_as(page))


def test_virtualtaobao_structure_and_determinism():
    root = _vt_dir()
    env = VirtualTaobaoEnv(root, 200, user_seed=3, seed=5)
    traj = _random_rollout(env)
    _check_layout(env, traj)
    assert 0 <= env.session_length.min() and env.session_length.max() <= 100

    again = VirtualTaobaoEnv(root, 200, user_seed=3, seed=5)
    assert torch.equal(_random_rollout(again)[keys.REWARD], traj[keys.REWARD])
    other = VirtualTaobaoEnv(root, 200, user_seed=3, seed=6)  # same users, other responses
    assert torch.equal(other.user_profile, env.user_profile)
    assert not torch.equal(_random_rollout(other)[keys.REWARD], traj[keys.REWARD])
    check_env_specs(other)
    assert torch.equal(other.reset()[keys.OBS][:, 88:], torch.zeros(200, 3))
    other.set_seed(5)  # reseeding replays the responses
    assert torch.equal(_random_rollout(other)[keys.REWARD], traj[keys.REWARD])


def test_virtualtaobao_missing_or_altered_files(tmp_path):
    with pytest.raises(FileNotFoundError, match=r"generator_model\.pt.*" + str(tmp_path)):
        VirtualTaobaoEnv(tmp_path, 10)
    for name in SHA1:
        (tmp_path / name).write_bytes(b"not the released weights")
    with pytest.raises(ValueError, match="sha1"):
        VirtualTaobaoEnv(tmp_path, 10)


def _ran(marker):  # what a pickled object runs when it is loaded as a full pickle
    Path(marker).write_text("code ran")


class _Payload:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return _ran, (self.marker,)


def test_virtualtaobao_files_load_as_weights_only(tmp_path, monkeypatch):
    """A model file that carries a pickled object (code to run) is refused, even with the expected sha1."""
    import hashlib
    import pickle

    from components.users import virtualtaobao

    marker = tmp_path / "marker"
    for name in SHA1:
        torch.save({"0.weight": _Payload(str(marker))}, tmp_path / name)
    monkeypatch.setattr(virtualtaobao, "SHA1", {name: hashlib.sha1((tmp_path / name).read_bytes()).hexdigest()
                                                for name in SHA1})
    error = None
    try:
        virtualtaobao.load_models(tmp_path)
    except Exception as e:  # which error it is, is checked below
        error = e
    assert not marker.exists(), "loading a model file ran the code pickled in it (torch.load without weights_only)"
    assert isinstance(error, pickle.UnpicklingError) and "eights only" in str(error), error


def test_synthetic_specs_determinism_and_regime():
    env = SyntheticUsersEnv(500, user_seed=1, seed=2)
    traj = _random_rollout(env)
    _check_layout(env, traj)
    clicks = traj[keys.REWARD]
    assert (clicks == 0).float().mean() > 0.75  # random recommendations: mostly no click
    again = SyntheticUsersEnv(500, user_seed=1, seed=2)
    assert torch.equal(_random_rollout(again)[keys.REWARD], clicks)
    check_env_specs(again)
    again.set_seed(2)
    assert torch.equal(_random_rollout(again)[keys.REWARD], clicks)

    # A recommendation aimed at each user's taste, holding the interest between two item
    # thresholds, makes users click steadily: no empty page, the same count page after page.
    taste = env.base_preference
    aimed = (2.95 * math.sqrt(27) * taste / taste.square().sum(-1, keepdim=True)).clamp(-1, 1)
    td = env.reset()
    clicks = []
    for _ in range(env.horizon):
        td[keys.ACTION] = aimed[td[keys.SYSTEM_INDEX]]
        td = env.step(td)[keys.NEXT]
        clicks.append(td[keys.REWARD].squeeze(-1))
    clicks = torch.stack(clicks, dim=1)
    assert (clicks > 0).all() and clicks.mean() > 3
    late = clicks[:, 5:]
    assert (late.max(1).values - late.min(1).values).float().mean() < 1


@pytest.mark.parametrize("make", [lambda: SyntheticUsersEnv(50, user_seed=1, seed=2, num_probe=10),
                                  lambda: VirtualTaobaoEnv(_vt_dir(), 50, seed=2, num_probe=10)],
                         ids=["synthetic", "virtualtaobao"])
def test_a_restored_random_state_replays_the_users_responses(make):
    """``rng_state`` holds every stream the users draw from: a resumed run's users answer the same."""
    env = make()
    _random_rollout(env)
    state = env.rng_state()
    first = _random_rollout(env, seed=1)
    env.set_rng_state(state)
    assert torch.equal(_random_rollout(env, seed=1)[keys.OBS], first[keys.OBS])


@pytest.mark.parametrize("ratio,k", [(0.005, 1), (0.01, 2), (0.015, 3)])
def test_fake_clicks_change_exactly_k_steps(ratio, k):
    n, T = 40, 10
    anomalous = choose_anomalous(n, 0.25, seed=0)
    fakes = FakeClicks(anomalous, ratio, horizon=T, seed=0)
    assert fakes.num_faked == k
    gen = torch.Generator().manual_seed(0)
    systems = torch.arange(n)
    fakes.reset(systems, systems, gen)
    reward = torch.full((n,), 5.0)  # every page has clicks, so a deflater can always fake
    delta = torch.stack([fakes(reward, systems, torch.full((n,), t), gen) - reward for t in range(T)], dim=1)
    assert torch.equal(delta[~anomalous], torch.zeros(int((~anomalous).sum()), T))
    assert torch.equal((delta[anomalous] != 0).sum(1), torch.full((int(anomalous.sum()),), k))
    assert torch.equal(delta[anomalous].sum(1), k * fakes.sign[anomalous])
    # Clamped to 0..10: nothing to take from 0 clicks, nothing to add to 10.
    assert fakes(torch.zeros(n), systems, torch.zeros(n, dtype=torch.long), gen).min() == 0
    assert fakes(torch.full((n,), 10.0), systems, torch.zeros(n, dtype=torch.long), gen).max() == 10


def test_fake_clicks_in_a_fleet_touch_only_fake_clickers():
    anomalous = choose_anomalous(300, 0.1, seed=4)
    clean = SyntheticUsersEnv(300, seed=7)
    fakes = FakeClicks(anomalous, 0.015, seed=1)
    faking = SyntheticUsersEnv(300, seed=7, reward_anomaly=fakes)
    assert torch.equal(faking.labels, anomalous)
    diff = _random_rollout(faking)[keys.REWARD] - _random_rollout(clean)[keys.REWARD]
    diff = diff.squeeze(-1)
    assert torch.equal(diff[~anomalous], torch.zeros_like(diff[~anomalous]))
    assert diff.abs().max() <= 1 and ((diff != 0).sum(1) <= 3).all()
    assert (diff[anomalous] != 0).any()


def test_choose_anomalous_and_sensor_faults():
    mask = choose_anomalous(1000, 0.1, seed=3)
    assert mask.sum() == 100 and torch.equal(mask, choose_anomalous(1000, 0.1, seed=3))
    assert not torch.equal(mask, choose_anomalous(1000, 0.1, seed=4))
    assert choose_anomalous(10, 0.05).sum() == 1  # half up
    with pytest.raises(ValueError, match="ratio"):
        choose_anomalous(10, 1.5)
    with pytest.raises(ValueError, match="ratio"):
        FakeClicks(mask, 0.1)  # 20 faked items > 10 pages
    idx = torch.tensor([0, 1])
    flags = torch.tensor([True, False])
    assert torch.equal(RewardBias(flags, 0.5)(torch.ones(2), idx, idx, None), torch.tensor([1.5, 1.0]))
    assert torch.equal(RewardScale(flags, 2.0)(torch.ones(2), idx, idx, None), torch.tensor([2.0, 1.0]))


def test_make_users(monkeypatch):
    env = make_users(SyntheticUsersEnv, 200, anomaly_ratio=0.05, fake_click_ratio=0.005, num_probe=32, seed=1)
    assert env.labels.sum() == 10 and env.num_probe == 32 and env.reward_anomaly.num_faked == 1
    with pytest.raises(TypeError, match="simulator='nope'"):
        make_users("nope", 10)
    monkeypatch.delenv(WEIGHTS_ENV_VAR, raising=False)
    with pytest.raises(ValueError, match=WEIGHTS_ENV_VAR):
        make_users(VirtualTaobaoEnv, 10)


def test_blank_pages_draw_no_click_so_a_faked_click_up_on_one_shows_without_noise():
    """intersad.probes.BlankPages on the synthetic users: every other page is the action 0, which no
    user clicks (interest 0 < the first threshold, whatever the logistic noise), so every inflater
    whose faked page is blank shows there and no normal user does; the policy's own pages are its."""
    from tensordict.nn import TensorDictModule

    from intersad.evaluation import probe
    from intersad.probes import BlankPages

    n = 2000
    anomalous = choose_anomalous(n, 0.05, seed=4)
    fakes = FakeClicks(anomalous, 0.015, seed=1)  # 3 faked pages each
    env = SyntheticUsersEnv(n, seed=7, reward_anomaly=fakes)
    gen = torch.Generator().manual_seed(0)
    direction = torch.rand(users_env.ACTION_DIM, generator=gen) * 2 - 1  # one page for everyone
    policy = TensorDictModule(lambda obs: direction.expand(*obs.shape[:-1], -1), in_keys=[keys.OBS],
                              out_keys=[keys.ACTION])
    td = probe(env, BlankPages(policy, 2))
    steps, actions = td[keys.STEP_COUNT][0, :, 0], td[keys.ACTION][0]
    blank = steps % 2 == 1
    assert blank.tolist() == [False, True] * (env.horizon // 2)
    assert (actions[blank] == 0).all() and torch.equal(actions[~blank], direction.expand(int((~blank).sum()), -1))
    clicks = td[keys.NEXT, keys.REWARD][..., 0][:, blank]  # [N, 5]
    assert (clicks[~anomalous] == 0).all()
    inflaters = anomalous & (fakes.sign > 0)
    faked_blank = fakes._faked[:, blank].any(1)
    assert torch.equal(clicks.sum(1) > 0, inflaters & faked_blank)
    assert torch.equal(td[keys.BLANK][..., 0], blank.expand(n, -1))  # for features(kind="reward_deviation")
    with pytest.raises(ValueError, match="every must be an int >= 1, got 0"):
        BlankPages(policy, 0)


def test_the_steadiest_gain_moves_users_held_at_a_click_threshold_into_the_band():
    """intersad.probes.steadiest_gain on the synthetic users: a probe holding every user's interest on
    the threshold between 1 and 2 clicks (1.15) leaves each page to the noise; at gain .8 (interest
    .92, mid-band) every user clicks once, page after page, and that gain is chosen, label-free."""
    from tensordict.nn import TensorDictModule

    from intersad.probes import ActionGain
    from intersad.steadiness import steadiest_gain, steadiness, tested_probe

    env = SyntheticUsersEnv(500, seed=3, satiation=0.0, drift=0.0)  # taste fixed: the interest is the probe's

    def at_threshold(obs):  # reads the hidden taste (a test's oracle): a = lam sign(w), interest lam |w|_1 / sqrt(27)
        taste = env.taste
        lam = 1.15 * math.sqrt(users_env.ACTION_DIM) / taste.abs().sum(-1, keepdim=True)
        return lam.clamp(max=1.0) * taste.sign()

    policy = TensorDictModule(at_threshold, in_keys=[keys.OBS], out_keys=[keys.ACTION])
    gain, scores = steadiest_gain(policy, env, [0.6, 0.8, 1.0], every=2)
    assert gain == 0.8 and scores[1] > 0.95 and scores[2] < 0.7, scores
    # the choice is the probe a recipe tests: the gain, then the blank pages
    tested, chosen, again = tested_probe(policy, 2, [0.6, 0.8, 1.0], calibration=lambda: env)
    assert (chosen, again) == (gain, scores) and isinstance(tested.policy, ActionGain) and tested.policy.gain == 0.8
    assert tested_probe(policy, 0, [1.0]) == (policy, 1.0, None)  # one gain: nothing to choose, no fleet built
    # a probe nobody answers is steady at no gain: ties keep the probe as trained (gain 1)
    blank = TensorDictModule(lambda obs: torch.zeros(*obs.shape[:-1], users_env.ACTION_DIM), in_keys=[keys.OBS],
                             out_keys=[keys.ACTION])
    assert steadiest_gain(blank, env, [0.5, 0.8, 1.0]) == (1.0, [0.0, 0.0, 0.0])
    # steadiness: the held pages (every 2nd left out) at the system's own median and >= 1
    reward = torch.tensor([[1.0, 0, 1, 0, 1, 0], [2, 0, 1, 5, 1, 0], [0, 0, 0, 0, 0, 0]])
    assert steadiness(reward, every=2) == pytest.approx(5 / 9)
    for bad in (0, -1.0, 1.5, True, "1"):
        with pytest.raises(ValueError, match=re.escape(f"ActionGain: gain must be a number in (0, 1], got {bad!r}")):
            ActionGain(policy, bad)
