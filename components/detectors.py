"""The shipped detectors: scikit-learn's outlier detectors under the PyOD contract (``intersad/detectors.py``).

Each takes its estimator's arguments plus ``contamination`` (the share of systems ``labels_`` and
``predict`` flag). ``DeepSVDD`` wraps PyOD's (``pip install -e ".[pyod]"``), which needs the
feature count at construction: it is built at ``fit``. Other PyOD detectors need no wrapper; the
short names of all of them are in ``components/registry.py``.
"""

from __future__ import annotations

from sklearn.ensemble import IsolationForest
from sklearn.neighbors import LocalOutlierFactor
from sklearn.pipeline import make_pipeline
from sklearn.preprocessing import StandardScaler
from sklearn.svm import OneClassSVM

from intersad.detectors import Detector, SklearnDetector


class IForest(SklearnDetector):
    """Isolation Forest (sklearn ``IsolationForest``); scores = -score_samples."""

    def __init__(self, n_estimators: int = 100, max_samples="auto", max_features: float = 1.0, random_state=None,
                 n_jobs=None, contamination: float = 0.1):
        self.n_estimators = n_estimators
        self.max_samples = max_samples
        self.max_features = max_features
        self.random_state = random_state
        self.n_jobs = n_jobs
        self.contamination = contamination

    def make_estimator(self):
        return IsolationForest(n_estimators=self.n_estimators, max_samples=self.max_samples,
                               max_features=self.max_features, random_state=self.random_state, n_jobs=self.n_jobs)


class LOF(SklearnDetector):
    """Local Outlier Factor, transductive: ``decision_scores_ = -negative_outlier_factor_``.

    Fitted with ``novelty=True`` only so that ``decision_function`` can also score new rows
    against the fitted fleet; sklearn computes ``negative_outlier_factor_`` identically for
    either setting, so the training scores are those of ``novelty=False``.
    """

    def __init__(self, n_neighbors: int = 20, metric: str = "minkowski", p: float = 2, n_jobs=None,
                 contamination: float = 0.1):
        self.n_neighbors = n_neighbors
        self.metric = metric
        self.p = p
        self.n_jobs = n_jobs
        self.contamination = contamination

    def make_estimator(self):
        return LocalOutlierFactor(n_neighbors=self.n_neighbors, metric=self.metric, p=self.p, novelty=True,
                                  n_jobs=self.n_jobs)

    def _fit_scores(self, X):
        self.detector_ = self.make_estimator().fit(X)
        return -self.detector_.negative_outlier_factor_


class OCSVM(SklearnDetector):
    """One-class SVM on standardised features (an RBF kernel is scale-sensitive); scores = -score_samples."""

    def __init__(self, kernel: str = "rbf", nu: float = 0.5, gamma="scale", standardize: bool = True,
                 contamination: float = 0.1):
        self.kernel = kernel
        self.nu = nu
        self.gamma = gamma
        self.standardize = standardize
        self.contamination = contamination

    def make_estimator(self):
        svm = OneClassSVM(kernel=self.kernel, nu=self.nu, gamma=self.gamma)
        return make_pipeline(StandardScaler(), svm) if self.standardize else svm


class DeepSVDD(Detector):
    """PyOD's ``DeepSVDD`` (Ruff et al., ICML 2018), built at ``fit`` with the feature count it needs."""

    def __init__(self, hidden_neurons=None, epochs: int = 100, batch_size: int = 32, random_state=None,
                 contamination: float = 0.1):
        self.hidden_neurons = hidden_neurons
        self.epochs = epochs
        self.batch_size = batch_size
        self.random_state = random_state
        self.contamination = contamination

    def _fit_scores(self, X):
        from pyod.models.deep_svdd import DeepSVDD as PyODDeepSVDD

        self.detector_ = PyODDeepSVDD(n_features=X.shape[1], hidden_neurons=self.hidden_neurons, epochs=self.epochs,
                                      batch_size=self.batch_size, random_state=self.random_state,
                                      contamination=self.contamination, verbose=0).fit(X)
        return self.detector_.decision_scores_

    def _score(self, X):
        return self.detector_.decision_function(X)
