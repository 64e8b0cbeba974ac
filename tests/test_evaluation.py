"""The test protocol: every method meets the same systems, states and noise; higher scores are more abnormal."""

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from components import registry
from components.detectors import LOF, OCSVM, IForest
from components.registry import DETECTORS, build
from intersad import keys
from intersad.defect_edits import Defect, actuator_gear
from intersad.evaluation import (
    Method,
    evaluate,
    probe,
    random_probing,
    response_spread,
    score,
    tables,
    unstable_systems,
)
from intersad.features import features
from intersad.probes import OpenLoopSequence, SharedRandomSequence

HORIZON, OBS_DIM, ACTION_DIM = 4, 17, 6
# three times the motor strength: any probe that moves the body shows it
STRONG_MOTORS = Defect(actuator_gear(["bthigh", "bshin", "bfoot", "fthigh", "fshin", "ffoot"], scale=3.0),
                       name="strong_motors")
RS_DETECTORS = {"iForest": IForest(), "LOF": LOF(), "OCSVM": OCSVM()}


def _test_fleet(defect=None, noise=0.05):
    def make(seed):
        return registry.make_fleet("cheetah", num_systems=40, anomaly_ratio=0.1, defect=defect, horizon=HORIZON,
                          obs_noise=noise, seed=seed)

    return make


def test_every_method_meets_the_same_initial_states_and_noise():
    """Methods differ by their probe and detector only: not by the states or noise draws they met."""
    met = []

    def scorer(fleet, seed):  # a method that probes on its own (as RRA): it sees the same fleet state
        met.append(fleet.reset()[keys.OBS].clone())
        return np.random.default_rng(seed).random(fleet.num_systems)

    def random_probe(repeat):
        return SharedRandomSequence(HORIZON, ACTION_DIM, seed=repeat)

    methods = [
        Method("A", random_probe, IForest()),
        Method("A again", random_probe, IForest()),
        Method("still", OpenLoopSequence(torch.zeros(HORIZON, ACTION_DIM)), IForest()),  # another probe altogether
        Method("own probes", None, scorer=scorer),
    ]
    results = evaluate(methods, _test_fleet(), repeats=2, progress=False)
    a, again, still = results["A"], results["A again"], results["still"]
    np.testing.assert_array_equal(a["features"], again["features"])  # the same states and noise, step by step
    np.testing.assert_array_equal(a["scores"], again["scores"])
    assert a["repeats"] == again["repeats"]
    # another probe meets the same initial states and reset noise, then moves the systems elsewhere
    np.testing.assert_array_equal(a["features"][:, :OBS_DIM], still["features"][:, :OBS_DIM])
    assert not np.array_equal(a["features"], still["features"])
    np.testing.assert_array_equal(met[0].numpy(), a["features"][:, :OBS_DIM])
    # a new repeat is a new fleet: other initial states and noise
    assert not torch.equal(met[0], met[1])


def test_the_response_is_the_state_sequence_one_step_later():
    """"response" (s_1..s_T) drops s_0, which no action has touched, and adds s_T, the last action's response."""
    fleet = _test_fleet()(0)

    def both(actions):
        fleet.set_seed(3)
        td = probe(fleet, OpenLoopSequence(actions))
        return features(td, "state"), features(td, "response")

    first = torch.zeros(HORIZON, ACTION_DIM)
    last_differs = first.clone()
    last_differs[-1] = 1.0
    state, response = both(first)
    assert response.shape == state.shape
    np.testing.assert_array_equal(response[:, :-OBS_DIM], state[:, OBS_DIM:])
    state_b, response_b = both(last_differs)
    np.testing.assert_array_equal(state, state_b)  # the state sequence never sees the last action's effect
    assert not np.allclose(response[:, -OBS_DIM:], response_b[:, -OBS_DIM:])


def test_a_blatant_defect_is_scored_higher_through_evaluate():
    """The whole path (probe, features, detector, scores, metrics): a defect every probe reveals has AUC > .9."""
    methods = random_probing("RS", HORIZON, ACTION_DIM, "state", RS_DETECTORS)
    results = evaluate(methods, _test_fleet(STRONG_MOTORS, noise=0.01), repeats=2, progress=False)
    assert set(results) == {m.name for m in methods}
    for name, r in results.items():
        assert all(rep["roc_auc"] > 0.9 for rep in r["repeats"]), (name, r["repeats"])
        labels, scores = r["labels"], r["scores"]
        assert labels.sum() == 4 and scores[labels].min() > np.median(scores[~labels]), name


@pytest.mark.parametrize("detector", sorted(DETECTORS))
def test_score_ranks_a_planted_outlier_first(detector):
    """``score`` returns anomaly scores, higher = more abnormal, whatever the detector."""
    obs = torch.from_numpy(np.random.default_rng(0).normal(size=(50, HORIZON, 3))).float()
    obs[17] += 8.0
    td = TensorDict({keys.OBS: obs}, batch_size=[50, HORIZON])
    x, scores = score(td, Method("m", None, detector=build("detector", detector)), seed=0)
    assert x.shape == (50, HORIZON * 3) and scores.shape == (50,)
    assert np.argmax(scores) == 17



def test_trained_seeds_pool_into_one_row_and_tables_split_the_supplementary():
    probe = OpenLoopSequence(torch.zeros(HORIZON, ACTION_DIM))
    methods = [Method("T", probe, IForest(), seed=0), Method("T", probe, IForest(), seed=3),
               Method("plain", probe, IForest())]
    methods += random_probing("RS", HORIZON, ACTION_DIM, "state", RS_DETECTORS)
    assert [m.key for m in methods[:3]] == ["T [seed 0]", "T [seed 3]", "plain"]
    results = evaluate(methods, _test_fleet(), repeats=2, progress=False)
    pooled = results["T"]
    assert [s["seed"] for s in pooled["per_seed"]] == [0, 3]
    assert len(pooled["repeats"]) == 4 and len(pooled["unstable"]) == 4  # two repeats of each seed
    assert pooled["summary"]["roc_auc_mean"] == pytest.approx(np.mean([r["roc_auc"] for r in pooled["repeats"]]))
    assert "per_seed" not in results["plain"]
    table = tables(results, methods)
    assert set(table["methods"]) == {"T", "plain", "RS-iForest", "RS-LOF", "RS-OCSVM"}
    assert set(table["supplementary"]) == {f"RS-{d} (per-system)" for d in ("iForest", "LOF", "OCSVM")}
    for row, entry in zip(table["methods"]["T"]["per_seed"], pooled["per_seed"]):
        assert type(row["seed"]) is int and row["seed"] == entry["seed"]
        assert row["roc_auc_mean"] == pytest.approx(entry["roc_auc_mean"]) and type(row["roc_auc_mean"]) is float
        assert set(row) == {"seed", "roc_auc_mean", "ap_mean", "precision_at_n_mean"}
    assert table["methods"]["plain"]["unstable"] == 0 and "per_seed" not in table["methods"]["plain"]


def test_evaluate_defaults_to_five_fleets_from_seed_0_and_refuses_no_repeats():
    seen = []

    def make(seed):
        seen.append(seed)
        return _test_fleet()(seed)

    evaluate([Method("still", OpenLoopSequence(torch.zeros(HORIZON, ACTION_DIM)), IForest())], make, progress=False)
    assert seen == [0, 1, 2, 3, 4]
    with pytest.raises(ValueError, match="repeats must be >= 1"):
        evaluate([], make, repeats=0, progress=False)
    assert len(evaluate([], make, repeats=1, progress=False)) == 0


def test_response_spread_is_the_across_system_variance_on_a_reseeded_fleet():
    fleet, policy = _test_fleet()(0), SharedRandomSequence(HORIZON, ACTION_DIM, seed=1)
    spread = response_spread(fleet, policy)
    assert spread == response_spread(fleet, policy, seed=0)  # re-seeded: the same states every call
    fleet.set_seed(0)
    obs = probe(fleet, policy)[keys.OBS].double()
    assert spread == pytest.approx(obs.var(0, unbiased=False).mean().item(), rel=1e-5)
    scale = torch.full((OBS_DIM,), 2.0)
    assert response_spread(fleet, policy, scale=scale) == pytest.approx(spread / 4, rel=1e-5)


def test_unstable_systems_is_one_flag_per_system():
    td = TensorDict({keys.OBS: torch.zeros(7, HORIZON, OBS_DIM)}, batch_size=[7, HORIZON])
    assert unstable_systems(td).tolist() == [False] * 7  # no flag: nothing can diverge
    flag = torch.zeros(7, HORIZON, 1, dtype=torch.bool)
    flag[2, 1:] = True
    td["next", keys.UNSTABLE] = flag
    assert unstable_systems(td).tolist() == [i == 2 for i in range(7)]


def test_a_one_step_probe_is_a_valid_protocol():
    def make(seed):
        return registry.make_fleet("cheetah", num_systems=30, anomaly_ratio=0.2, defect=STRONG_MOTORS, horizon=1,
                                   seed=seed)

    methods = [Method("one step", OpenLoopSequence(torch.ones(1, ACTION_DIM)), IForest(), "state")]
    r = evaluate(methods, make, repeats=1, progress=False)["one step"]
    assert r["labels"].sum() == 6 and r["unstable"] == [[]]
    assert r["features"].shape == (30, OBS_DIM)  # one observed state per step


def test_evaluation_shows_a_progress_bar_by_default(capsys):
    evaluate([Method("still", OpenLoopSequence(torch.zeros(HORIZON, ACTION_DIM)), IForest())], _test_fleet(), repeats=1)
    assert "evaluate" in capsys.readouterr().err
