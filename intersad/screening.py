"""Screening: probe every system of a fleet once with a trained probe, rank them, write what was found.

The product's last step, with no labels needed: ``screen`` probes the fleet, scores each system
with the method's detector (fitted on this fleet, as the test protocol does), and writes
``scores.csv`` (system, score, rank, flagged, unstable) and ``ranking.png`` into a directory. Tied
scores share a rank (competition ranking: 1, 2, 2, 4), and a system that went unstable under the
probe ranks above every stable one. ``flagged`` answers "is it anomalous" as the detector itself
does, from the same fit: PyOD's ``labels_``, 1 above its ``threshold_`` (the ``1 - contamination``
quantile of the fleet's scores: ``contamination=0.1`` flags the top 10%); a system that went unstable
is flagged too. Given labels, it also reports ROC-AUC and average precision.
"""

from __future__ import annotations

import csv
from pathlib import Path
from typing import Sequence

import numpy as np

from intersad import keys
from intersad.detectors import seeded
from intersad.evaluation import Method, probe, unstable_first, unstable_systems
from intersad.features import features
from intersad.metrics import detection_metrics

TOP_NAMED = 10  # systems named on ranking.png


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


def fit_and_flag(td, method: Method, seed: int) -> tuple[np.ndarray, np.ndarray, float | None]:
    """``evaluation.score``'s scores of the probed ``td`` (per probing slot; unstable systems lifted
    above all), and from the same fitted detector which systems it flags and its threshold.

    A flag is the detector's own: PyOD's ``labels_`` if it sets them, else its scores above its
    ``threshold_``, else its ``predict`` of the fitted rows, else (no threshold of its own) the
    contamination rule PyOD's detectors follow, its raw scores above their ``1 - contamination``
    quantile; a detector with none of these flags nothing. Unstable systems are flagged. The
    threshold (None where the detector has none) is on the raw scores, which stable systems keep.
    """
    detector = seeded(method.detector, seed)
    x = features(td, kind=method.feature, encoder=method.encoder)
    raw = np.asarray(detector.fit(x).decision_scores_, dtype=np.float64)
    unstable = unstable_systems(td)
    threshold = getattr(detector, "threshold_", None)
    threshold = None if threshold is None else float(threshold)
    contamination = getattr(detector, "contamination", None)
    if getattr(detector, "labels_", None) is not None:
        flagged = np.asarray(detector.labels_).astype(bool)
    elif threshold is not None:
        flagged = raw > threshold
    elif hasattr(detector, "predict"):
        flagged = np.asarray(detector.predict(x)).astype(bool)
    elif isinstance(contamination, float) and 0 < contamination < 1:
        threshold = float(np.percentile(raw, 100 * (1 - contamination)))
        flagged = raw > threshold
    else:
        flagged = np.zeros(len(raw), dtype=bool)
    return unstable_first(raw, unstable), flagged | unstable, threshold


def screen(fleet, method: Method, out_dir: str | Path, *, names: Sequence[str] | None = None,
           labels: Sequence[bool | None] | None = None, seed: int = 0, top_k: int = 10, diagnosis=None) -> dict:
    """Probe and rank every system of ``fleet`` (all of them in one probing batch) with ``method``.

    Writes ``out_dir/scores.csv`` (system, score, rank, flagged, unstable, sorted by rank, with a
    ``label`` column if ``labels`` are given, empty for a system labelled None) and
    ``out_dir/ranking.png`` (the top ``TOP_NAMED`` named, flagged ones marked, the threshold drawn).
    Returns ``{"systems", "scores", "ranks", "flagged", "threshold", "unstable", "top", "metrics",
    "labelled"}``; ``flagged`` is the detector's own verdict (``fit_and_flag``), ``threshold`` its
    threshold on the scores (None if it has none), ``top`` ``(name, score, rank)`` rows;
    ``metrics`` (ROC-AUC, AP, precision@n) are over the ``labelled`` systems (those with a label),
    None without labels or with one class only.

    With ``diagnosis`` (an ``intersad.diagnosis.Diagnosis`` of the method's probe on the fleet's nominal
    body) the flagged systems are diagnosed, as a group and one by one: ``out_dir/diagnosis.csv``
    (``write_diagnosis``) and ``diagnosis.png``, and the return value's ``"diagnosis"``: ``{"group":
    Finding, "systems": {name: Finding}}`` (None when nothing is flagged).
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
    scores, flags, threshold = fit_and_flag(td, method, seed)
    order = td[keys.SYSTEM_INDEX][:, 0].numpy()  # probing slot -> system
    scores_by_system = np.empty(n)
    scores_by_system[order] = scores
    flagged = np.zeros(n, dtype=bool)
    flagged[order] = flags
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
        w.writerow(["system", "score", "rank", "flagged", "unstable"] + (["label"] if labels is not None else []))
        for i in by_rank:
            w.writerow([csv_cell(names[i]), f"{scores_by_system[i]:.6g}", int(rank[i]), int(flagged[i]),
                        int(unstable[i])] + ([int(labels[i]) if known[i] else ""] if labels is not None else []))
    _plot_ranking(out / "ranking.png", [names[i] for i in by_rank], scores_by_system[by_rank], rank[by_rank],
                  flagged[by_rank], threshold, unstable[by_rank], None if labels is None else labels[by_rank],
                  metrics, known[by_rank])
    top = [(names[i], float(scores_by_system[i]), int(rank[i])) for i in by_rank[:top_k]]
    found = {"systems": names, "scores": scores_by_system, "ranks": rank, "flagged": flagged, "threshold": threshold,
             "unstable": unstable, "top": top, "metrics": metrics, "labelled": int(known.sum())}
    if diagnosis is not None:
        slots = np.flatnonzero(flags)  # the flagged systems' probing slots, in rank order below
        slots = slots[np.argsort(rank[order[slots]], kind="stable")]
        x = features(td, kind=method.feature, encoder=method.encoder)[slots]
        found["diagnosis"] = write_diagnosis(out, diagnosis, x, [names[i] for i in order[slots]], rank[order[slots]])
    return found


def write_diagnosis(out: Path, diagnosis, x: np.ndarray, names: list[str], rank: np.ndarray) -> dict | None:
    """Diagnose the systems whose responses are the rows of ``x`` (flagged, in rank order), one by one and
    as a group (``Diagnosis.flagged``: of those with a single cause of their own); write
    ``out/diagnosis.csv``: the group's row first (system ``flagged group (k of n: ...)``), then one
    row per system (its rank, its cause or "no single cause", the change: relative, -0.2 for 20% less,
    or N m/rad where added, the confidence that one cause explains it, and the runner-up causes with
    their probabilities), and ``out/diagnosis.png`` (the group's most likely causes and their changes).
    None, and no file, if ``x`` is empty."""
    if len(x) == 0:
        return None
    group, each, members = diagnosis.flagged(x, top=GROUP_CAUSES)
    with open(out / "diagnosis.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["system", "rank", "cause", "change", "confidence", "alternatives"])
        which = "all" if members.all() else "those with a single cause"
        head = f"flagged group ({int(members.sum())} of {len(x)}: {which})"
        for name, r, finding in [(head, "", group)] + list(zip(names, rank.tolist(), each)):
            top = finding.causes[0]  # change: relative (-0.2: 20% less), or N m/rad where added
            cause, change = ((top.where + (" (added, N m/rad)" if top.added else ""), f"{top.change:.4g}")
                             if finding.single_cause else ("no single cause", ""))
            others = finding.causes[1:] if finding.single_cause else finding.causes
            w.writerow([csv_cell(name), r, csv_cell(cause), change, f"{finding.confidence:.3f}",
                        csv_cell("; ".join(f"{c} (p={c.probability:.2f})" for c in others[:3]))])
    _plot_diagnosis(out / "diagnosis.png", group, int(members.sum()))
    return {"group": group, "systems": dict(zip(names, each)), "group_of": [n for n, m in zip(names, members) if m]}


GROUP_CAUSES = 8  # causes drawn on diagnosis.png


def _plot_diagnosis(path: Path, group, count: int) -> None:
    """The flagged group's most likely causes, each a bar of its estimated change (best fit to the group's
    mean response), its probability beside it."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    causes = group.causes[::-1]  # the most likely at the top
    fig, ax = plt.subplots(figsize=(8, 0.45 * len(causes) + 1.4))
    values = [c.change if c.added else 100 * c.change for c in causes]
    colors = ["tab:red" if i == len(causes) - 1 and group.single_cause else "tab:gray" for i in range(len(causes))]
    y = np.arange(len(causes))
    ax.barh(y, values, color=colors)
    ax.set_yticks(y, [c.where for c in causes], fontsize=8)
    for i, (c, v) in enumerate(zip(causes, values)):
        ax.annotate(f"{c.size}  p={c.probability:.2f}", xy=(v, i), xytext=(4 if v >= 0 else -4, 0),
                    textcoords="offset points", ha="left" if v >= 0 else "right", va="center", fontsize=8)
    ax.axvline(0, color="k", linewidth=0.8)
    lim = max(abs(v) for v in values) * 1.6 or 1.0
    ax.set_xlim(-lim, lim)
    ax.set_xlabel("estimated change (% of the nominal value; N m/rad where added)")
    verdict = str(group.causes[0]) if group.single_cause else "no single cause"
    ax.set_title(f"{count} flagged systems with a single cause: {verdict} (confidence {group.confidence:.3f})",
                 fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _shorten(name: str, width: int = 28) -> str:
    return name if len(name) <= width else name[: width - 1] + "\u2026"


def label_heights(scores: np.ndarray, k: int, column: int, low: float, high: float,
                  room: float = 0.5) -> tuple[np.ndarray, float]:
    """Where the names of the top ``k`` of ``scores`` (sorted, descending) go on ranking.png: ``k``
    heights, evenly spaced in a column above every point right of rank ``column``, and the y-axis top
    that leaves that column at least ``room`` of the axis height (raised above ``high`` if need be)."""
    span = max(high - low, 1e-12)
    floor = scores[column] + 0.1 * span if column < len(scores) else low  # clear of the points under the column
    top = max(high + 0.04 * span, (floor - room * low) / (1 - room))  # (top - floor) >= room * (top - low)
    return np.linspace(top - 0.03 * (top - low), floor, k) if k > 1 else np.array([top - 0.03 * (top - low)]), top


def _plot_ranking(path: Path, names: list[str], scores: np.ndarray, rank: np.ndarray, flagged: np.ndarray,
                  threshold: float | None, unstable: np.ndarray, labels, metrics, known) -> None:
    """The fleet by rank: every system's score, the flagged ones ringed, the detector's threshold as a
    dashed line, and the top ``TOP_NAMED`` named in a column beside them (flagged names in bold)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(scores)
    fig, ax = plt.subplots(figsize=(9, 4.8))
    x = np.arange(1, n + 1)
    if labels is None:
        ax.scatter(x, scores, s=10, c="tab:blue", label="system", zorder=2)
    else:
        if not known.all():
            ax.scatter(x[~known], scores[~known], s=10, c="tab:gray", label="unlabelled", zorder=2)
        normal, anomalous = known & ~labels, known & labels
        ax.scatter(x[normal], scores[normal], s=10, c="tab:blue", label="labelled normal", zorder=2)
        ax.scatter(x[anomalous], scores[anomalous], s=28, marker="x", c="tab:red", label="labelled anomalous",
                   zorder=3)
    if flagged.any():
        ax.scatter(x[flagged], scores[flagged], s=70, facecolors="none", edgecolors="tab:orange", linewidths=1.4,
                   label=f"flagged by the detector ({int(flagged.sum())})", zorder=4)
    if unstable.any():
        ax.scatter(x[unstable], scores[unstable], s=110, marker="s", facecolors="none", edgecolors="k",
                   label="unstable (flagged)", zorder=4)
    if threshold is not None:
        ax.axhline(threshold, color="tab:orange", linestyle="--", linewidth=1.2, zorder=1,
                   label=f"detector threshold {threshold:.4g}")
    low, high = float(scores.min()), float(scores.max())
    k = min(TOP_NAMED, n)
    column = max(k + 1, int(0.18 * n))  # the names' column starts here, right of the points they name
    heights, top = label_heights(scores, k, min(column, n - 1), low, high)
    ax.set_ylim(low - 0.04 * max(high - low, 1e-12), top)
    ax.set_xlim(0, n + 1)
    for i in range(k):
        ax.annotate(f"{rank[i]}. {_shorten(names[i])}", xy=(x[i], scores[i]), xytext=(column, heights[i]),
                    fontsize=8, va="center", ha="left", fontweight="bold" if flagged[i] else "normal",
                    color="tab:orange" if flagged[i] else "black",
                    bbox=dict(boxstyle="square,pad=0.1", facecolor="white", edgecolor="none", alpha=0.85),
                    arrowprops=dict(arrowstyle="-", color="0.6", linewidth=0.6, shrinkA=2, shrinkB=3), zorder=5)
    ax.set_xlabel("rank (1 = most anomalous)")
    ax.set_ylabel("anomaly score")
    title = f"{n} systems screened, {int(flagged.sum())} flagged"
    if metrics:
        over = "" if known.all() else f" over the {int(known.sum())} labelled"
        title += f": ROC-AUC {metrics['roc_auc']:.3f}, AP {metrics['ap']:.3f}{over}"
    ax.set_title(title, fontsize=10)
    ax.legend(loc="upper right", fontsize=8, framealpha=0.9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
