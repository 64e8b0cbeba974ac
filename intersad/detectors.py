"""The detector contract: PyOD's, so a PyOD detector drops in unchanged.

A detector is an unfitted estimator whose constructor arguments are its whole configuration
(scikit-learn's ``get_params`` / ``set_params``, so ``sklearn.base.clone`` copies it). Fitted on the
rows ``X`` of a fleet's features, it sets

- ``decision_scores_``: the rows' anomaly scores, higher = more abnormal;
- ``threshold_``: the ``1 - contamination`` quantile of those scores, and ``labels_``: 1 above it;

and scores new rows with ``decision_function`` and labels them with ``predict``. InterSAD scores
transductively: it fits on the fleet it screens and reads ``decision_scores_`` (``fit_scores``).
Detectors see feature arrays only, never labels. Concrete detectors live in
``components/detectors.py``; any scikit-learn outlier detector (higher = normal) drops in through
``SklearnDetector``.
"""

from __future__ import annotations

import numpy as np
from sklearn.base import BaseEstimator, clone
from sklearn.utils import check_array
from sklearn.utils.validation import check_is_fitted


class Detector(BaseEstimator):
    """PyOD's ``BaseDetector`` contract: subclasses implement ``_fit_scores(X)`` and ``_score(X)``."""

    def __init__(self, contamination: float = 0.1):
        self.contamination = contamination

    def fit(self, X, y=None):
        if not 0 < self.contamination <= 0.5:
            raise ValueError(f"{type(self).__name__}: contamination={self.contamination} must be in (0, 0.5]")
        X = check_array(X)
        self.decision_scores_ = np.asarray(self._fit_scores(X), dtype=float)
        self.threshold_ = float(np.percentile(self.decision_scores_, 100 * (1 - self.contamination)))
        self.labels_ = (self.decision_scores_ > self.threshold_).astype(int)
        return self

    def decision_function(self, X) -> np.ndarray:
        check_is_fitted(self, "decision_scores_")
        return np.asarray(self._score(check_array(X)), dtype=float)

    def predict(self, X) -> np.ndarray:
        """1 for rows scored above ``threshold_`` (anomalous), else 0."""
        return (self.decision_function(X) > self.threshold_).astype(int)

    def fit_predict(self, X, y=None) -> np.ndarray:
        return self.fit(X).labels_

    def _fit_scores(self, X) -> np.ndarray:
        raise NotImplementedError

    def _score(self, X) -> np.ndarray:
        raise NotImplementedError


class SklearnDetector(Detector):
    """Any scikit-learn outlier detector under the contract: scores = -score_samples.

    The estimator (``estimator``, or a subclass's ``make_estimator()``) is cloned at ``fit``. For
    ``LocalOutlierFactor(novelty=False)``, which cannot score new rows, the training scores are
    ``-negative_outlier_factor_`` and ``decision_function`` is unavailable.
    """

    def __init__(self, estimator=None, contamination: float = 0.1):
        self.estimator = estimator
        self.contamination = contamination

    def make_estimator(self):
        return clone(self.estimator)

    def _fit_scores(self, X):
        self.detector_ = self.make_estimator().fit(X)
        if hasattr(self.detector_, "score_samples"):
            return -self.detector_.score_samples(X)
        return -self.detector_.negative_outlier_factor_

    def _score(self, X):
        return -self.detector_.score_samples(X)


def as_detector(detector):
    """``detector`` checked against the contract; a scikit-learn estimator is wrapped in ``SklearnDetector``."""
    if isinstance(detector, type):
        raise TypeError(f"detector {detector.__name__}: pass an instance (its arguments are its configuration)")
    if type(detector).__module__.startswith("sklearn."):
        return SklearnDetector(detector)
    missing = [m for m in ("fit", "decision_function", "get_params", "set_params") if not hasattr(detector, m)]
    if missing:
        raise TypeError(f"{detector!r} does not follow the detector contract (missing {', '.join(missing)}): "
                        f"see intersad.detectors")
    return detector


def seeded(detector, seed: int | None):
    """An unfitted copy of ``detector`` (``sklearn.base.clone``) whose ``random_state`` is ``seed``,
    if it takes one: every repeat and every method then meets detectors seeded alike."""
    detector = clone(as_detector(detector))
    if seed is not None and "random_state" in detector.get_params(deep=False):
        detector.set_params(random_state=seed)
    return detector


def fit_scores(detector, X) -> np.ndarray:
    """Transductive anomaly scores of the rows of ``X`` (higher = more abnormal)."""
    return np.asarray(detector.fit(X).decision_scores_, dtype=float)
