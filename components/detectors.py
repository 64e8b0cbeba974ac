"""The shipped detectors: scikit-learn's outlier detectors under the PyOD contract (``intersad/detectors.py``).

Each takes its estimator's arguments plus ``contamination`` (the share of systems ``labels_`` and
``predict`` flag; ``KNN``'s neighbour count too, by default). ``DeepSVDD`` wraps PyOD's (``pip
install -e ".[pyod]"``), which needs the feature count at construction: it is built at ``fit``.
Other PyOD detectors need no wrapper; the short names of all of them are in
``components/registry.py``. ``BatchIForest`` is the same isolation forest grown in vectorised
numpy, all trees at once: the sensitivity proxy's stand-in for ``IForest`` (``proxy.surrogates``),
fitted hundreds of times a search."""

from __future__ import annotations

import numpy as np
from sklearn.ensemble import IsolationForest
from sklearn.neighbors import LocalOutlierFactor, NearestNeighbors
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


def _average_path(n) -> np.ndarray:
    """c(n): the mean path length of an unsuccessful search in a binary search tree of n points
    (Liu, Ting & Zhou 2008), the depth an isolation tree's leaf of n points still stands for."""
    n = np.asarray(n, dtype=float)
    out = np.zeros_like(n)
    out[n == 2] = 1.0
    big = n > 2
    out[big] = 2.0 * (np.log(n[big] - 1.0) + np.euler_gamma) - 2.0 * (n[big] - 1.0) / n[big]
    return out


class BatchIForest(Detector):
    """Isolation Forest (Liu, Ting & Zhou 2008) grown level by level for all trees at once in numpy.

    The algorithm of scikit-learn's ``IsolationForest`` with its defaults: each tree isolates
    ``min(max_samples, n)`` rows drawn without replacement by splits on a uniformly drawn feature at
    a uniform threshold between the node's extremes, to depth ``ceil(log2(max_samples))``; a row's
    score is ``2 ** (-mean path length / c(max_samples))``, a leaf of m rows adding ``c(m)``. It differs
    in its random numbers only (and in a node whose drawn feature is constant becoming a leaf, where
    scikit-learn draws another feature). scikit-learn grows each tree in its own Python call (~0.4 s
    for 100 trees on 500 rows); here the forest is ~20 numpy calls a level (~10 ms).
    """

    def __init__(self, n_estimators: int = 100, max_samples: int = 256, random_state=None,
                 contamination: float = 0.1):
        self.n_estimators = n_estimators
        self.max_samples = max_samples
        self.random_state = random_state
        self.contamination = contamination

    def _fit_scores(self, X):
        if not (isinstance(self.n_estimators, int) and self.n_estimators >= 1):
            raise ValueError(f"BatchIForest: n_estimators={self.n_estimators!r} must be an int >= 1")
        if not (isinstance(self.max_samples, int) and self.max_samples >= 2):
            raise ValueError(f"BatchIForest: max_samples={self.max_samples!r} must be an int >= 2")
        rng = np.random.default_rng(self.random_state)
        n, d = X.shape
        trees, psi = self.n_estimators, min(self.max_samples, n)
        depth = max(int(np.ceil(np.log2(psi))), 1)
        # every tree a complete binary tree of `nodes` slots (node k's children 2k+1, 2k+2), all trees
        # in flat arrays: tree t's node k at t * nodes + k
        nodes = 2 ** (depth + 1) - 1
        feature, threshold = np.zeros(trees * nodes, dtype=np.int32), np.zeros(trees * nodes)
        child = np.repeat(np.arange(trees * nodes, dtype=np.int32), 2)  # [2g, 2g + 1]: left, right; a leaf: itself
        size = np.zeros(trees * nodes, dtype=np.int32)
        tree = np.repeat(np.arange(trees, dtype=np.int32), psi)  # each sampled row's tree
        sample = np.argpartition(rng.random((trees, n)), psi - 1, axis=1)[:, :psi].ravel()  # no replacement
        rows = sample * d  # each sampled row's offset in X, flat
        at = tree * nodes  # each sampled row's node, flat
        for level in range(depth):
            first, width = 2 ** level - 1, 2 ** level  # this level's slots of each tree
            slots = (np.arange(trees)[:, None] * nodes + first + np.arange(width)).ravel()
            feature[slots] = rng.integers(0, d, size=slots.size)
            values = np.take(X.ravel(), rows + np.take(feature, at))
            here = at % nodes >= first  # rows not isolated in a leaf above
            group = (tree * width + at % nodes - first)[here]  # the row's slot among `slots`
            lo, hi = np.full(slots.size, np.inf), np.full(slots.size, -np.inf)
            np.minimum.at(lo, group, values[here])
            np.maximum.at(hi, group, values[here])
            count = np.bincount(group, minlength=slots.size)
            size[slots] = count
            can = (count > 1) & (hi > lo)  # the rest become leaves
            split = slots[can]
            threshold[split] = lo[can] + rng.random(split.size) * (hi[can] - lo[can])
            k = split % nodes
            child[2 * split], child[2 * split + 1] = split + k + 1, split + k + 2
            at = np.take(child, 2 * at + (values > np.take(threshold, at)))
        size += (np.bincount(at, minlength=size.size) * (size == 0)).astype(np.int32)  # the last level's leaves
        self.feature_, self.threshold_nodes_, self.child_ = feature, threshold, child
        self.depth_, self.nodes_ = depth, nodes
        # a leaf's path: its depth, plus c(its rows) for the rows it did not isolate
        self.extra_ = _average_path(np.arange(psi + 1))[size] + np.tile(np.floor(np.log2(np.arange(nodes) + 1)), trees)
        self.scale_ = float(_average_path(psi))
        # the fleet's own scores: a sampled row's leaf is known from the growth; the rest walk the trees
        leaf = np.zeros((trees, n), dtype=np.int32)
        leaf[tree, sample] = at
        unseen = np.ones((trees, n), dtype=bool)
        unseen[tree, sample] = False
        t, i = np.nonzero(unseen)
        leaf[t, i] = self._walk(X, (t * nodes).astype(np.int32), (i * d).astype(np.int32))
        return self._from_leaves(leaf)

    def _score(self, X):
        n, d = X.shape
        start = np.repeat(np.arange(self.n_estimators, dtype=np.int32) * self.nodes_, n)  # [trees x rows], flat
        offset = np.tile(np.arange(n, dtype=np.int32) * d, self.n_estimators)
        return self._from_leaves(self._walk(X, start, offset).reshape(self.n_estimators, n))

    def _walk(self, X, at, offset):
        """The leaf each (tree, row) pair ends in, from its root ``at`` and its row's offset in ``X``."""
        flat = X.ravel()
        for _ in range(self.depth_):  # np.take: ~2x faster than fancy indexing on 1-D arrays
            right = np.take(flat, offset + np.take(self.feature_, at)) > np.take(self.threshold_nodes_, at)
            at = np.take(self.child_, 2 * at + right)
        return at

    def _from_leaves(self, leaf):
        """2 ** (-mean path / c(psi)) from each row's leaf in every tree, ``[trees, rows]``."""
        return 2.0 ** (-self.extra_[leaf].mean(axis=0) / self.scale_)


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


class KNN(Detector):
    """k-nearest-neighbour distance (Angiulli & Pizzuti, PKDD 2002): each system's mean Euclidean
    distance to its ``n_neighbors`` nearest others, on standardised features.

    ``n_neighbors="auto"`` takes ``ceil(contamination * N)`` of a fleet of N: at least as many
    neighbours as the fleet holds defective systems. A defect every defective system shares makes
    them respond alike, so they cluster; with fewer neighbours than the cluster holds they are one
    another's and read as dense, i.e. normal (cheetah's searched probes, 1000 systems, 100
    defective, thick defect: ROC-AUC .86 with k = 1, .98 with 10, .995 with 100; docs/results.md).
    """

    def __init__(self, n_neighbors="auto", standardize: bool = True, n_jobs=None, contamination: float = 0.1):
        self.n_neighbors = n_neighbors
        self.standardize = standardize
        self.n_jobs = n_jobs
        self.contamination = contamination

    def _fit_scores(self, X):
        n = len(X)
        k = int(np.ceil(self.contamination * n)) if self.n_neighbors == "auto" else self.n_neighbors
        if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or not 1 <= k < n:
            raise ValueError(f"KNN: n_neighbors={self.n_neighbors!r} must be 'auto' or an integer in [1, {n - 1}] "
                             f"for {n} systems")
        self.scaler_ = StandardScaler().fit(X) if self.standardize else None
        self.k_ = int(k)
        self.neighbors_ = NearestNeighbors(n_neighbors=self.k_, n_jobs=self.n_jobs).fit(self._scaled(X))
        return self.neighbors_.kneighbors()[0].mean(1)  # no query: each row's neighbours leave out itself

    def _score(self, X):
        return self.neighbors_.kneighbors(self._scaled(X))[0].mean(1)

    def _scaled(self, X):
        return X if self.scaler_ is None else self.scaler_.transform(X)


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
