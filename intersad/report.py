"""What a run leaves behind: ``results.json``, a markdown table, ROC curves and an embedding plot.

It must not compute results: it formats what ``intersad.evaluation.evaluate`` measured.
"""

from __future__ import annotations

import hashlib
import json
import re
import textwrap
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # no screen on a training machine
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from sklearn.decomposition import PCA  # noqa: E402
from sklearn.metrics import roc_curve  # noqa: E402


def write_json(path: str | Path, payload: dict) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(payload, indent=2, default=float))
    tmp.replace(path)


def file_suffixes(tags: list[dict]) -> list[str]:
    """A file-name suffix per section's tags (``{"defect": "thick_cheetah", "obs_noise": 0.02}`` ->
    ``_defectthick_cheetah_obs_noise0.02``): a defect is named by its name (an edit list by
    ``edits``), made safe for a file name; suffixes that would collide get a stable short hash of
    their tags."""

    def part(value) -> str:
        if isinstance(value, dict) and isinstance(value.get("name"), str):
            value = value["name"]
        elif isinstance(value, (dict, list, tuple)):
            value = "edits"
        return re.sub(r"[^A-Za-z0-9._-]+", "_", str(value)).strip("_") or "_"

    suffixes = ["".join(f"_{k}{part(v)}" for k, v in t.items()) for t in tags]
    return [s if suffixes.count(s) == 1 else
            f"{s}_{hashlib.sha1(json.dumps(t, sort_keys=True, default=str).encode()).hexdigest()[:8]}"
            for s, t in zip(suffixes, tags)]


def markdown_table(methods: dict, title: str | None = None) -> str:
    """A markdown table of ROC-AUC and AP, mean +- std, one row per method; with training seeds,
    the worst seed's ROC-AUC too."""
    seeded = any("roc_auc_seed_min" in s for s in methods.values())
    lines = [f"### {title}", ""] if title else []
    lines += ["| method | ROC-AUC | AP | precision@n |" + (" worst seed |" if seeded else ""),
              "|---|---|---|---|" + ("---|" if seeded else "")]
    for name, s in methods.items():
        p_at_n = f"{s['precision_at_n_mean']:.3f}" if "precision_at_n_mean" in s else "-"
        worst = (f" {s['roc_auc_seed_min']:.3f} |" if "roc_auc_seed_min" in s else " - |") if seeded else ""
        lines.append(
            f"| {name} | {s['roc_auc_mean']:.3f} ± {s['roc_auc_std']:.3f} "
            f"| {s['ap_mean']:.3f} ± {s['ap_std']:.3f} | {p_at_n} |{worst}"
        )
    return "\n".join(lines)


def _wrapped(title: str, width: int = 58) -> str:
    """A title broken into lines that fit a 5.5-inch figure (matplotlib clips one long line)."""
    return "\n".join(textwrap.fill(part, width) for part in title.split("\n"))


def plot_roc(results: dict, path: str | Path, title: str = "") -> None:
    """ROC curves of every method on the first test repeat (the legend gives that repeat's ROC-AUC)."""
    fig, ax = plt.subplots(figsize=(5.5, 5))
    for name, r in results.items():
        fpr, tpr, _ = roc_curve(r["labels"], r["scores"])
        ax.plot(fpr, tpr, label=f"{name} ({r['repeats'][0]['roc_auc']:.3f})")
    ax.plot([0, 1], [0, 1], color="grey", linestyle=":", linewidth=1)
    heading = f"{title}\nROC curves of the first test fleet" if title else "ROC curves of the first test fleet"
    ax.set(xlabel="false positive rate", ylabel="true positive rate")
    ax.set_title(_wrapped(heading), fontsize=9)
    ax.legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def points_with_counts(xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The distinct rows of ``xy`` and how many systems sit on each (many users can click alike)."""
    points, counts = np.unique(np.round(np.asarray(xy, dtype=np.float64), 9), axis=0, return_counts=True)
    return points, counts


def plot_embedding(x: np.ndarray, labels: np.ndarray, path: str | Path, title: str) -> None:
    """2-D PCA of per-system features (state sequences, embeddings, rewards), anomalies as red crosses.

    Systems with identical features share one marker whose area grows with their count, so a point
    where hundreds of normal systems sit is not hidden under one anomaly.
    """
    x = np.asarray(x, dtype=np.float64).reshape(len(x), -1)
    xy = PCA(n_components=2).fit_transform(x) if x.shape[1] > 2 else np.pad(x, ((0, 0), (0, 2 - x.shape[1])))
    labels = np.asarray(labels, dtype=bool)
    fig, ax = plt.subplots(figsize=(5.5, 5))
    for group, style in ((~labels, dict(alpha=0.5, label="normal")),
                         (labels, dict(alpha=0.9, color="tab:red", marker="x", label="anomalous"))):
        points, counts = points_with_counts(xy[group])
        ax.scatter(*points.T, s=8 * np.sqrt(counts), **style)
    repeated = points_with_counts(xy)[1].max() > 1
    ax.set(xlabel="PC 1", ylabel="PC 2")
    ax.set_title(_wrapped(title + ("\n(marker area: systems at that point)" if repeated else "")), fontsize=9)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
