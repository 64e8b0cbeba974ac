"""Detection metrics against the hidden labels, and their summary over repeats.

Scores are higher = more abnormal; labels are True (or 1) for anomalous systems. Every metric
needs both classes present and raises otherwise. Summaries use the population standard deviation
(ddof=0), as the paper's tables.
"""

from __future__ import annotations

import numpy as np
from sklearn.metrics import average_precision_score


def _check(labels, scores) -> tuple[np.ndarray, np.ndarray]:
    labels = np.asarray(labels).astype(bool).ravel()
    scores = np.asarray(scores, dtype=float).ravel()
    if labels.shape != scores.shape:
        raise ValueError(f"{labels.size} labels but {scores.size} scores")
    n_anomalous = int(labels.sum())
    if n_anomalous in (0, labels.size):
        raise ValueError(f"both classes must be present: {n_anomalous} anomalous of {labels.size} systems")
    if not np.isfinite(scores).all():
        raise ValueError(f"{int((~np.isfinite(scores)).sum())} non-finite scores")
    return labels, scores


def roc_auc(labels, scores) -> float:
    """The probability that an anomaly outscores a normal system, ties counting half (the Mann-Whitney
    statistic over midranks: what ``sklearn.metrics.roc_auc_score`` computes, without its ~2 ms of
    input validation, which a probe search pays hundreds of times)."""
    labels, scores = _check(labels, scores)
    order = np.argsort(scores, kind="stable")
    ranked = scores[order]
    # midranks: each run of tied scores gets the mean of the ranks it spans
    starts = np.flatnonzero(np.r_[True, ranked[1:] != ranked[:-1]])
    ends = np.r_[starts[1:], ranked.size]
    ranks = np.empty(ranked.size)
    ranks[order] = np.repeat((starts + ends + 1) / 2.0, ends - starts)
    positives = int(labels.sum())
    negatives = labels.size - positives
    return float((ranks[labels].sum() - positives * (positives + 1) / 2.0) / (positives * negatives))


def average_precision(labels, scores) -> float:
    labels, scores = _check(labels, scores)
    return float(average_precision_score(labels, scores))


def precision_at_n(labels, scores, n: int | None = None) -> float:
    """Fraction of anomalies among the n top-scored systems (n = number of true anomalies by default).

    Ties at the cut are broken by system order.
    """
    labels, scores = _check(labels, scores)
    n = int(labels.sum()) if n is None else int(n)
    if not 1 <= n <= labels.size:
        raise ValueError(f"n={n} must be in [1, {labels.size}]")
    top = np.argsort(-scores, kind="stable")[:n]
    return float(labels[top].mean())


def detection_metrics(labels, scores) -> dict[str, float]:
    """``{"roc_auc", "ap", "precision_at_n"}`` of one scoring (the names the reports use)."""
    return {
        "roc_auc": roc_auc(labels, scores),
        "ap": average_precision(labels, scores),
        "precision_at_n": precision_at_n(labels, scores),
    }


def summarize(results: list[dict[str, float]]) -> dict[str, float]:
    """``{metric_mean, metric_std}`` over per-repeat dicts with the same keys (population std)."""
    if not results:
        raise ValueError("summarize needs at least one result")
    names = list(results[0])
    for i, r in enumerate(results):
        if set(r) != set(names):
            raise ValueError(f"repeat {i} has metrics {sorted(r)}, repeat 0 has {sorted(names)}")
    out = {}
    for name in names:
        values = np.array([r[name] for r in results], dtype=float)
        out[f"{name}_mean"] = float(values.mean())
        out[f"{name}_std"] = float(values.std(ddof=0))
    return out
