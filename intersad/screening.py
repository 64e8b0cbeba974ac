"""Screening: probe every system of a fleet once with a trained probe, rank them, write what was found.

The product's last step, with no labels needed: ``screen`` probes the fleet, scores each system
with the method's detector (fitted on this fleet, as the test protocol does), and writes
``scores.csv`` (system, score, rank, unstable) and ``ranking.png`` into a directory. Tied scores
share a rank (competition ranking: 1, 2, 2, 4), and a system that went unstable under the probe
ranks above every stable one. Given labels, it also reports ROC-AUC and average precision.
"""

from __future__ import annotations

import csv
from pathlib import Path
from typing import Sequence

import numpy as np

from intersad import keys
from intersad.evaluation import Method, probe, score, unstable_systems
from intersad.metrics import detection_metrics


def ranks(scores: np.ndarray) -> np.ndarray:
    """1 for the most anomalous; tied scores share the best rank of their group."""
    descending = np.sort(-np.asarray(scores, dtype=float))
    return np.searchsorted(descending, -np.asarray(scores, dtype=float), side="left") + 1


def csv_cell(value):
    """``value`` safe to open in a spreadsheet: text starting with ``= + - @`` (or a tab or carriage
    return) would run as a formula, so it is prefixed with ``'`` (OWASP's CSV-injection rule)."""
    if isinstance(value, str) and value.startswith(("=", "+", "-", "@", "\t", "\r")):
        return "'" + value
    return value


def screen(fleet, method: Method, out_dir: str | Path, *, names: Sequence[str] | None = None,
           labels: Sequence[bool | None] | None = None, seed: int = 0, top_k: int = 10) -> dict:
    """Probe and rank every system of ``fleet`` (all of them in one probing batch) with ``method``.

    Writes ``out_dir/scores.csv`` (sorted by rank, with a ``label`` column if ``labels`` are given,
    empty for a system labelled None) and ``out_dir/ranking.png``. Returns ``{"systems", "scores",
    "ranks", "unstable", "top", "metrics", "labelled"}``; ``metrics`` (ROC-AUC, AP, precision@n) are
    over the ``labelled`` systems (those with a label), None without labels or with one class only.
    """
    n = fleet.num_systems
    if n < 2:
        raise ValueError(f"screening ranks systems against each other: the fleet has {n} system, needs >= 2")
    if fleet.num_probe != n:
        raise ValueError(f"screening probes every system at once: num_probe={fleet.num_probe} != {n} systems")
    names = [str(i) for i in range(n)] if names is None else [str(x) for x in names]
    if len(names) != n or (labels is not None and len(labels) != n):
        raise ValueError(f"{len(names)} names and {None if labels is None else len(labels)} labels for {n} systems")
    fleet.set_seed(seed)
    td = probe(fleet, method.policy(0))
    _, scores = score(td, method, seed)
    order = td[keys.SYSTEM_INDEX][:, 0].numpy()  # probing slot -> system
    scores_by_system = np.empty(n)
    scores_by_system[order] = scores
    unstable = np.zeros(n, dtype=bool)
    unstable[order] = unstable_systems(td)
    rank = ranks(scores_by_system)
    known = np.zeros(n, dtype=bool) if labels is None else np.array([x is not None for x in labels])
    labels = None if labels is None else np.array([bool(x) for x in labels])  # an unlabelled one: False, not read
    metrics = None
    if labels is not None and 0 < labels[known].sum() < known.sum():
        metrics = detection_metrics(labels[known], scores_by_system[known])

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    by_rank = np.argsort(rank, kind="stable")
    with open(out / "scores.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["system", "score", "rank", "unstable"] + (["label"] if labels is not None else []))
        for i in by_rank:
            w.writerow([csv_cell(names[i]), f"{scores_by_system[i]:.6g}", int(rank[i]), int(unstable[i])]
                       + ([int(labels[i]) if known[i] else ""] if labels is not None else []))
    _plot_ranking(out / "ranking.png", scores_by_system[by_rank], unstable[by_rank],
                  None if labels is None else labels[by_rank], metrics, known[by_rank])
    top = [(names[i], float(scores_by_system[i]), int(rank[i])) for i in by_rank[:top_k]]
    return {"systems": names, "scores": scores_by_system, "ranks": rank, "unstable": unstable, "top": top,
            "metrics": metrics, "labelled": int(known.sum())}


def _plot_ranking(path: Path, scores: np.ndarray, unstable: np.ndarray, labels, metrics, known) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 3.5))
    x = np.arange(1, len(scores) + 1)
    if labels is None:
        ax.scatter(x, scores, s=8, c="tab:blue", label="system")
    else:
        if not known.all():
            ax.scatter(x[~known], scores[~known], s=8, c="tab:gray", label="unlabelled")
        normal, anomalous = known & ~labels, known & labels
        ax.scatter(x[normal], scores[normal], s=8, c="tab:blue", label="labelled normal")
        ax.scatter(x[anomalous], scores[anomalous], s=24, marker="x", c="tab:red", label="labelled anomalous")
    if unstable.any():
        ax.scatter(x[unstable], scores[unstable], s=60, facecolors="none", edgecolors="k", label="unstable")
    ax.set_xlabel("rank (1 = most anomalous)")
    ax.set_ylabel("anomaly score")
    title = f"{len(scores)} systems screened"
    if metrics:
        over = "" if known.all() else f" over the {int(known.sum())} labelled"
        title += f": ROC-AUC {metrics['roc_auc']:.3f}, AP {metrics['ap']:.3f}{over}"
    ax.set_title(title)
    ax.legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
