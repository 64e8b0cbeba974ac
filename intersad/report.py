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


LINE_STYLES = ("-", "--", ":", "-.")
MARKERS = (None, "o", "s", "^", "v", "D", "P", "X")
MAIN_METHODS = ("InterSAD-T", "InterSAD-R")  # drawn first and thickest where present


def method_styles(names) -> dict[str, dict]:
    """A line style per method, ``{name: matplotlib keyword arguments}``, in drawing order: the main
    method (``MAIN_METHODS``, else the first name) first, thickest and on top, in blue and solid.

    Method ``i`` takes tab10 colour ``i % 10`` and dash ``(i + i // 20) % 4`` of ``LINE_STYLES``:
    neighbours differ in both, and no two of the first 40 share colour and dash; past 40 a marker
    (``MARKERS``) tells each group of 40 apart. So any number of methods reads apart in a legend."""
    names = list(dict.fromkeys(names))
    main = next((n for n in names if n in MAIN_METHODS), names[0] if names else None)
    order = ([main] if main is not None else []) + [n for n in names if n != main]
    colours = plt.get_cmap("tab10").colors
    styles = {}
    for i, name in enumerate(order):
        style = dict(color=colours[i % 10], linestyle=LINE_STYLES[(i + i // 20) % 4],
                     linewidth=2.8 if i == 0 else 1.5, zorder=3 if i == 0 else 2)
        marker = MARKERS[(i // 40) % len(MARKERS)]
        if marker is not None:
            style.update(marker=marker, markevery=0.1, markersize=4)
        styles[name] = style
    return styles


def _legend_outside(ax, title: str | None = None) -> None:
    ax.legend(loc="upper left", bbox_to_anchor=(1.02, 1.0), borderaxespad=0.0, fontsize=8, handlelength=3.4,
              title=title, title_fontsize=8, frameon=False)


def plot_roc(results: dict, path: str | Path, title: str = "") -> None:
    """ROC curves of every method on the first test repeat (the legend, right of the axes, gives that
    repeat's ROC-AUC); each method a colour and dash of its own (``method_styles``)."""
    styles = method_styles(results)
    fig, ax = plt.subplots(figsize=(5.5, 5.0))  # the legend widens the saved image (bbox_inches="tight")
    for name, style in styles.items():
        r = results[name]
        fpr, tpr, _ = roc_curve(r["labels"], r["scores"])
        ax.plot(fpr, tpr, label=f"{name} ({r['repeats'][0]['roc_auc']:.3f})", **style)
    ax.plot([0, 1], [0, 1], color="grey", linestyle=":", linewidth=1, zorder=1)
    heading = f"{title}\nROC curves of the first test fleet" if title else "ROC curves of the first test fleet"
    ax.set(xlabel="false positive rate", ylabel="true positive rate", xlim=(-0.01, 1.01), ylim=(-0.01, 1.01))
    ax.set_aspect("equal")
    ax.grid(alpha=0.25)
    ax.set_title(_wrapped(heading), fontsize=9)
    _legend_outside(ax, "method (ROC-AUC)")
    fig.savefig(path, dpi=120, bbox_inches="tight")
    plt.close(fig)


def plot_gains(choices: list[dict], gains: list[float], path: str | Path, title: str = "") -> None:
    """Each trained probe's steadiness against its gain (``intersad.steadiness``; ``choices``: the
    recipe's ``results.json["gains"]``), the gain kept ringed."""
    fig, ax = plt.subplots(figsize=(5.5, 3.5))
    for c in choices:
        (line,) = ax.plot(gains, c["steadiness"], marker=".", label=f"{c['method']}, seed {c['seed']}: {c['gain']:g}")
        ax.plot([c["gain"]], [max(c["steadiness"])], marker="o", markersize=9, fillstyle="none", color=line.get_color())
    ax.set(xlabel="gain (test.gains)", ylabel="normal users' pages at their own count", ylim=(-0.02, 1.02))
    ax.grid(alpha=0.25)
    ax.set_title(_wrapped(f"{title}\nsteadiness of the calibration fleet" if title else "steadiness"), fontsize=9)
    _legend_outside(ax, "probe, seed: gain kept")
    fig.savefig(path, dpi=120, bbox_inches="tight")
    plt.close(fig)


def _tag_text(value) -> str:
    """A section's tag value as a label: a defect by its name (an edit list: ``edits``)."""
    if isinstance(value, dict) and isinstance(value.get("name"), str):
        return value["name"]
    if isinstance(value, (dict, list, tuple)):
        return "edits"
    return str(value)


def section_labels(tags: list[dict]) -> tuple[list[str], str]:
    """An x tick label per section's tags, and the axis' name: the tag's name where the sections
    differ in one tag only (``fake_click_ratio``), else each label ``key=value, ...``."""
    keys = list(dict.fromkeys(k for t in tags for k in t))
    if len(keys) == 1:
        return [_tag_text(t.get(keys[0], "-")) for t in tags], keys[0]
    return [", ".join(f"{k}={_tag_text(v)}" for k, v in t.items()) or "-" for t in tags], "setting"


def plot_summary(sections: list[tuple[dict, dict]], path: str | Path, title: str = "") -> None:
    """One figure of every setting (``Run.report``'s sections, e.g. one per fake-click ratio): ROC-AUC
    and, beside it, AP of each method, mean +- std over the test fleets, a line per method in its
    ``plot_roc`` style."""
    names = list(dict.fromkeys(n for _, results in sections for n in results))
    styles = method_styles(names)
    ticks, axis = section_labels([t for t, _ in sections])
    x = np.arange(len(sections), dtype=float)
    width = 0.3 / max(len(styles), 1)  # the methods' points side by side at each setting, their bars apart
    fig, axes = plt.subplots(1, 2, figsize=(11.5, 4.6), sharex=True)
    for ax, metric, label in zip(axes, ("roc_auc", "ap"), ("ROC-AUC", "AP")):
        for k, (name, style) in enumerate(styles.items()):
            mean = np.array([r[name]["summary"][f"{metric}_mean"] if name in r else np.nan for _, r in sections])
            std = np.array([r[name]["summary"][f"{metric}_std"] if name in r else np.nan for _, r in sections])
            ax.errorbar(x + (k - (len(styles) - 1) / 2) * width, mean, yerr=std, capsize=2, elinewidth=0.8,
                        label=name, **{"marker": "o", "markersize": 4, **style})
        long = max(map(len, ticks)) > 12
        ax.set_xticks(x, ticks, rotation=20 if long else 0, ha="right" if long else "center", fontsize=8)
        ax.set(xlabel=axis, ylabel=f"{label} (mean ± std)", ylim=(-0.02, 1.02))
        ax.grid(alpha=0.25)
        ax.set_title(label, fontsize=9)
    fig.suptitle(_wrapped(title or "every setting", 110), fontsize=9)
    _legend_outside(axes[-1], "method")
    fig.savefig(path, dpi=120, bbox_inches="tight")
    plt.close(fig)


def results_table(sections: list[tuple[dict, dict]]) -> tuple[list[str], list[list]]:
    """The printed tables as one: ``(columns, rows)``, a row per setting and method (its tags, the
    method, every summary value), for ``wandb.Table``."""
    keys = list(dict.fromkeys(k for t, _ in sections for k in t))
    metrics = list(dict.fromkeys(m for _, results in sections for r in results.values() for m in r["summary"]))
    rows = [[_tag_text(t.get(k, "")) for k in keys] + [name] + [float(r["summary"].get(m, np.nan)) for m in metrics]
            for t, results in sections for name, r in results.items()]
    return keys + ["method"] + metrics, rows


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
