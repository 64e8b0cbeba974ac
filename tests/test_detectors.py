"""Detectors (PyOD contract, drop-ins), feature extraction, metrics."""

import numpy as np
import pytest
import torch
from sklearn.base import BaseEstimator
from sklearn.ensemble import IsolationForest
from sklearn.exceptions import NotFittedError
from sklearn.neighbors import LocalOutlierFactor
from tensordict import TensorDict

from components import registry
from components.detectors import KNN, LOF, OCSVM, BatchIForest, IForest
from components.encoders import LSTMSeq, make_encoder
from components.registry import DETECTORS, build
from intersad import keys
from intersad.detectors import SklearnDetector, as_detector, fit_scores, seeded
from intersad.features import features
from intersad.metrics import average_precision, detection_metrics, precision_at_n, roc_auc, summarize


def planted(n=60, dim=5, seed=0):
    """A Gaussian cloud with one far outlier at row 17."""
    X = np.random.default_rng(seed).normal(size=(n, dim))
    X[17] += 8.0
    return X


SHIPPED = ("iforest", "lof", "ocsvm", "knn", "batch_iforest")  # the rest of DETECTORS is PyOD's (the [pyod] extra)


@pytest.mark.parametrize("name", sorted(DETECTORS))
def test_each_detector_ranks_a_planted_outlier_first(name):
    if name not in SHIPPED:
        pytest.importorskip("pyod")
    detector = seeded(build("detector", name if name != "deepsvdd" else {"name": name, "epochs": 20}), 0)
    scores = fit_scores(detector, planted())
    assert scores.shape == (60,) and np.argmax(scores) == 17
    assert np.argmax(detector.decision_function(planted(seed=1))) == 17  # scores new rows too


@pytest.mark.parametrize("name", SHIPPED)
def test_shipped_detectors_keep_pyods_contract(name):
    """threshold_ / labels_ / predict as PyOD's BaseDetector computes them; unfitted use refused."""
    X = planted(n=200)
    detector = build("detector", {"name": name, "contamination": 0.05})
    with pytest.raises(NotFittedError):
        detector.decision_function(X)
    detector.fit(X)
    scores = detector.decision_scores_
    assert detector.threshold_ == np.percentile(scores, 95)
    np.testing.assert_array_equal(detector.labels_, (scores > detector.threshold_).astype(int))
    assert detector.labels_.sum() == 10 and detector.labels_[17] == 1
    np.testing.assert_array_equal(detector.predict(X[:20]), (detector.decision_function(X[:20]) >
                                                            detector.threshold_).astype(int))
    with pytest.raises(ValueError, match="contamination=0.7"):
        build("detector", {"name": name, "contamination": 0.7}).fit(X)


def test_pyod_detectors_by_name_and_target_match_pyod_itself():
    pyod = pytest.importorskip("pyod.models.ecod")
    X = planted()
    reference = pyod.ECOD().fit(X).decision_scores_
    for value in ("ecod", {"_target_": "pyod.models.ecod.ECOD"}):
        np.testing.assert_allclose(fit_scores(seeded(build("detector", value), 0), X), reference)
    assert registry.label({"_target_": "pyod.models.ecod.ECOD"}) == "ECOD" == registry.label("ecod")


def test_configuration_is_the_constructor():
    detector = build("detector", {"name": "iforest", "n_estimators": 10, "random_state": 3})
    assert detector.get_params()["n_estimators"] == 10
    a = fit_scores(detector, planted())
    b = fit_scores(build("detector", {"name": "iforest", "n_estimators": 10, "random_state": 3}), planted())
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(fit_scores(seeded(IForest(n_estimators=10), 3), planted()), a)  # seeded alike
    with pytest.raises(KeyError, match="iforest"):
        build("detector", "nearest")
    assert "n_trees" in registry.rule("detector")({"name": "iforest", "n_trees": 5})  # refused, named
    assert registry.rule("detector")({"_target_": "no.such.Detector"}).startswith("_target_ 'no.such.Detector'")
    assert registry.rule("detector")("iforest") is None


def test_lof_is_transductive():
    X = planted()
    reference = LocalOutlierFactor(n_neighbors=20, novelty=False).fit(X)
    np.testing.assert_allclose(fit_scores(LOF(), X), -reference.negative_outlier_factor_)


def test_sklearn_and_pyod_detectors_drop_in():
    X = planted()
    wrapped = as_detector(IsolationForest(random_state=0))
    assert isinstance(wrapped, SklearnDetector) and np.argmax(fit_scores(wrapped, X)) == 17
    lof = as_detector(LocalOutlierFactor())  # novelty=False: training scores only
    assert np.argmax(fit_scores(lof, X)) == 17

    class PyODStyle(BaseEstimator):  # what a pyod.models.* detector looks like
        def fit(self, X, y=None):
            self.center_ = X.mean(0)
            self.decision_scores_ = self.decision_function(X)
            return self

        def decision_function(self, X):
            return np.linalg.norm(X - self.center_, axis=1)

    pyod_like = PyODStyle()
    assert as_detector(pyod_like) is pyod_like and np.argmax(fit_scores(seeded(pyod_like, 0), X)) == 17
    with pytest.raises(TypeError, match="get_params"):
        as_detector(object())


def test_non_finite_features_are_refused():
    X = planted()
    X[3, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        fit_scores(OCSVM(), X)


# ---------------------------------------------------------------------- features
N, T, OBS, ACT = 7, 4, 3, 2


def fleet_rollout():
    g = torch.Generator().manual_seed(0)
    return TensorDict(
        {
            keys.OBS: torch.randn(N, T, OBS, generator=g),
            keys.ACTION: torch.randn(N, T, ACT, generator=g),
            (keys.NEXT, keys.OBS): torch.randn(N, T, OBS, generator=g),
            (keys.NEXT, keys.REWARD): torch.randn(N, T, 1, generator=g),
            keys.LABEL: torch.zeros(N, T, dtype=torch.bool),
        },
        batch_size=[N, T],
    )


def test_feature_kinds():
    td = fleet_rollout()
    state = features(td, "state")
    assert state.shape == (N, T * OBS) and state.dtype == np.float64
    np.testing.assert_allclose(state[2, OBS : 2 * OBS], td[keys.OBS][2, 1].numpy(), rtol=1e-6)
    trajectory = features(td, "trajectory")
    assert trajectory.shape == (N, T * (OBS + ACT))
    first_pair = torch.cat([td[keys.OBS][0, 0], td[keys.ACTION][0, 0]]).numpy()
    np.testing.assert_allclose(trajectory[0, : OBS + ACT], first_pair, rtol=1e-6)
    with_final = features(td, "state", final_state=True)
    np.testing.assert_allclose(with_final[:, -OBS:], td[keys.NEXT, keys.OBS][:, -1].numpy(), rtol=1e-6)
    assert features(td, "reward").shape == (N, T)
    encoder = make_encoder(LSTMSeq, OBS, ACT, hidden=8, embed_dim=5)
    assert features(td, "embedding", encoder=encoder).shape == (N, T * 5)
    np.testing.assert_array_equal(features(td, "state", encoder=encoder), state)
    with pytest.raises(ValueError, match="encoder"):
        features(td, "embedding")
    with pytest.raises(ValueError, match="kind"):
        features(td, "labels")


def test_reward_deviation_is_each_reward_less_the_system_s_own_median():
    td = fleet_rollout()
    clicks = torch.full((N, T, 1), 2.0)
    clicks[:, :, 0] += torch.arange(N).unsqueeze(-1)  # each system its own level
    clicks[3, 1] += 1  # one faked click
    clicks[4, 0] = 0  # a page apart from the rest: the median is still the typical level
    td.set((keys.NEXT, keys.REWARD), clicks)
    deviation = features(td, "reward_deviation")
    expected = np.zeros((N, T))
    expected[3, 1], expected[4, 0] = 1, -6
    np.testing.assert_array_equal(deviation, expected)
    reward = features(fleet_rollout(), "reward")
    median = np.sort(reward, axis=1)[:, (T - 1) // 2 : (T - 1) // 2 + 1]  # the lower median of an even count
    np.testing.assert_allclose(features(fleet_rollout(), "reward_deviation"), reward - median, rtol=1e-6)


def test_reward_deviation_measures_the_level_off_the_blank_steps_which_keep_their_reward():
    """With ``keys.BLANK`` (intersad.probes.BlankPages): the level is the other steps' median, and a
    blank step deviates by its reward, from the nothing it expects (unmarked, by minus the level)."""
    td = fleet_rollout()
    blank = (torch.arange(T) == T - 1).expand(N, T).unsqueeze(-1)  # the last step
    clicks = torch.where(blank, 0.0, 2.0 + torch.arange(N).view(N, 1, 1).float())  # level 2 + i off the blanks
    clicks[3, T - 1] = 1  # a faked click up on the blank step
    clicks[4, 0] -= 1  # a faked click fewer on another
    td.set((keys.NEXT, keys.REWARD), clicks)
    expected = np.zeros((N, T))
    expected[3, T - 1], expected[4, 0] = 1, -1
    assert (features(td, "reward_deviation")[:, T - 1] < 0).all()  # unmarked: the blank step reads below the level
    td.set(keys.BLANK, blank)
    np.testing.assert_array_equal(features(td, "reward_deviation"), expected)
    td.set(keys.BLANK, torch.ones_like(blank))  # nothing but blanks: the level is 0
    np.testing.assert_array_equal(features(td, "reward_deviation"), clicks[..., 0].numpy())


# ---------------------------------------------------------------------- metrics
def test_metrics_on_a_known_ranking():
    labels = np.array([0, 0, 1, 0, 1, 0])
    perfect = np.array([0.1, 0.2, 0.9, 0.3, 0.8, 0.0])
    assert roc_auc(labels, perfect) == 1.0 and average_precision(labels, perfect) == 1.0
    assert precision_at_n(labels, perfect) == 1.0
    one_hit = np.array([0.1, 0.95, 0.9, 0.3, 0.2, 0.0])  # top 2: a normal, then an anomaly
    assert precision_at_n(labels, one_hit) == 0.5 and precision_at_n(labels, one_hit, n=1) == 0.0
    # 5 of the 8 (anomaly, normal) pairs ordered right
    assert roc_auc(torch.tensor(labels, dtype=torch.bool), torch.tensor(one_hit)) == pytest.approx(5 / 8)
    assert set(detection_metrics(labels, perfect)) == {"roc_auc", "ap", "precision_at_n"}


def test_metrics_need_both_classes():
    for metric in (roc_auc, average_precision, precision_at_n):
        with pytest.raises(ValueError, match="both classes"):
            metric(np.zeros(5), np.arange(5.0))


def test_summarize_uses_population_std():
    summary = summarize([{"roc_auc": 0.8, "average_precision": 0.5}, {"roc_auc": 0.9, "average_precision": 0.7}])
    assert summary["roc_auc_mean"] == pytest.approx(0.85)
    assert summary["roc_auc_std"] == pytest.approx(0.05)  # ddof=0
    assert set(summary) == {"roc_auc_mean", "roc_auc_std", "average_precision_mean", "average_precision_std"}
    with pytest.raises(ValueError, match="repeat 1"):
        summarize([{"roc_auc": 0.8}, {"ap": 0.5}])


def test_precision_at_n_accepts_1_to_all_systems():
    labels = np.array([0, 0, 1, 0, 1, 0])
    scores = np.array([0.1, 0.95, 0.9, 0.3, 0.2, 0.0])
    assert precision_at_n(labels, scores, n=2) == precision_at_n(labels, scores) == 0.5  # n = number of anomalies
    assert precision_at_n(labels, scores, n=1) == 0.0
    assert precision_at_n(labels, scores, n=len(labels)) == pytest.approx(2 / 6)  # every system: the anomaly rate
    for n in (0, len(labels) + 1):
        with pytest.raises(ValueError, match=rf"n={n} must be in \[1, 6\]"):
            precision_at_n(labels, scores, n=n)


# ------------------------------------------------------------------------------ BatchIForest
def test_batch_iforest_is_scikit_learns_isolation_forest_in_expectation():
    """With many trees both converge to the same expected path length per row: the same algorithm."""
    rng = np.random.default_rng(0)
    X = np.vstack([rng.normal(size=(450, 20)), rng.normal(size=(50, 20)) * 1.6])  # a scattered group
    ours = fit_scores(BatchIForest(n_estimators=2000, random_state=0), X)
    theirs = -IsolationForest(n_estimators=2000, random_state=0).fit(X).score_samples(X)
    from scipy.stats import spearmanr

    assert spearmanr(ours, theirs)[0] > 0.97
    assert abs(ours.mean() - theirs.mean()) < 0.005  # the same score scale (2 ** (-E[h] / c(psi)))
    labels = np.r_[np.zeros(450), np.ones(50)]
    assert abs(roc_auc(labels, ours) - roc_auc(labels, theirs)) < 0.01


def test_batch_iforest_is_deterministic_for_a_seed_and_scores_new_rows_as_its_own():
    X = planted(n=300, dim=8)
    a, b = BatchIForest(random_state=3).fit(X), BatchIForest(random_state=3).fit(X)
    np.testing.assert_array_equal(a.decision_scores_, b.decision_scores_)
    assert not np.array_equal(a.decision_scores_, BatchIForest(random_state=4).fit(X).decision_scores_)
    np.testing.assert_array_equal(a.decision_function(X), a.decision_scores_)
    assert np.argmax(a.decision_scores_) == 17


@pytest.mark.parametrize("n", [2, 3, 17, 256, 257])
def test_batch_iforest_takes_any_fleet_size_and_constant_features(n):
    X = planted(n=max(n, 18), dim=4)[:n]
    X[:, 1] = 0.5  # a constant feature: never split on
    scores = fit_scores(BatchIForest(n_estimators=20, random_state=0), X)
    assert scores.shape == (n,) and np.isfinite(scores).all() and (scores > 0).all() and (scores <= 1).all()
    same = fit_scores(BatchIForest(n_estimators=5, random_state=0), np.ones((n, 3)))  # nothing to isolate
    assert np.allclose(same, same[0])


def test_batch_iforest_refuses_bad_arguments_naming_them():
    with pytest.raises(ValueError, match="n_estimators=0"):
        BatchIForest(n_estimators=0).fit(planted())
    with pytest.raises(ValueError, match="max_samples=1"):
        BatchIForest(max_samples=1).fit(planted())


def test_knn_scores_are_the_mean_distance_to_the_k_nearest_others_on_standardised_features():
    X = planted(n=50, dim=3) * np.array([1.0, 10.0, 0.1])
    detector = KNN(n_neighbors=4).fit(X)
    Z = (X - X.mean(0)) / X.std(0)
    distances = np.linalg.norm(Z[:, None] - Z[None], axis=-1)
    np.fill_diagonal(distances, np.inf)  # a system is not its own neighbour
    np.testing.assert_allclose(detector.decision_scores_, np.sort(distances, 1)[:, :4].mean(1))
    assert KNN(contamination=0.05).fit(X).k_ == 3  # "auto": ceil(0.05 * 50)


def test_knn_auto_reaches_past_a_cluster_of_like_defects():
    """60 systems sharing one defect cluster far from 940 normal ones: with fewer neighbours than
    the cluster holds, its members are one another's neighbours and read as normal."""
    rng = np.random.default_rng(0)
    X = rng.normal(size=(1000, 4))
    X[:60] = 4.0 + 0.2 * rng.normal(size=(60, 4))
    y = np.arange(1000) < 60
    assert roc_auc(y, KNN(n_neighbors=5).fit(X).decision_scores_) < 0.1
    assert roc_auc(y, KNN().fit(X).decision_scores_) > 0.99  # k = 100 > 60


@pytest.mark.parametrize("k", [0, 50, 2.5, "five", True])
def test_knn_refuses_a_neighbour_count_it_cannot_take_naming_it(k):
    with pytest.raises(ValueError, match=rf"KNN: n_neighbors={k!r} must be 'auto' or an integer in \[1, 49\]"):
        KNN(n_neighbors=k).fit(planted(n=50))


def test_roc_auc_by_midranks_is_scikit_learns():
    from sklearn.metrics import roc_auc_score

    rng = np.random.default_rng(1)
    for trial in range(50):
        n = int(rng.integers(4, 300))
        labels = np.arange(n) < max(1, n // 7)
        scores = rng.integers(0, 6, size=n).astype(float) if trial % 2 else rng.normal(size=n)  # ties, or none
        assert roc_auc(labels, scores) == pytest.approx(roc_auc_score(labels, scores), abs=1e-12)
