"""Runs side by side: ``intersad compare RUN_DIR [RUN_DIR ...]`` (any runs, or a sweep's directory: its jobs).

Reads each run's ``results.json`` (InterSAD-T's ``{"methods": ...}`` or ``{"runs": [{tags, "methods"}]}``
with ``test.defects`` / ``test.obs_noise``; InterSAD-R's runs by anomaly strength), and returns one
markdown table of every method's ROC-AUC, AP and precision@n, a column group per run, a row per method
(and setting), headed by the config keys whose values differ between the runs (from each
``results.json``'s ``config``); ``plot`` draws ``compare.png``, ROC-AUC per method grouped by run.
It reads files only: no torch, no components.
"""

from __future__ import annotations

import json
from pathlib import Path

from intersad.config import ConfigError, flatten, shown

IGNORED = ("run_dir",)  # differs between any two runs: each run is named by its directory instead
METRICS = (("roc_auc", "ROC-AUC"), ("ap", "AP"), ("precision_at_n", "p@n"))


def load(run: str | Path) -> dict:
    """A run's ``results.json`` (``run``: its directory, or the file)."""
    path = Path(run)
    path = path / "results.json" if path.is_dir() else path
    if not path.is_file():
        raise ConfigError(f"{run}: no results.json (a run that has not finished, or not a run directory)")
    try:
        payload = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ConfigError(f"{path}: not a results.json ({e})") from e
    if not isinstance(payload, dict) or not ("methods" in payload or "runs" in payload):
        raise ConfigError(f"{path}: no \"methods\" or \"runs\" (not a recipe's results.json)")
    return payload


def expand(runs: list[str | Path]) -> list[Path]:
    """The runs named: a run's directory or its results.json, or a sweep's directory (``-m``), which
    stands for its jobs' directories with a results.json, in job order (``<sweep>/0``, ``<sweep>/1``...)."""
    out = []
    for run in map(Path, runs):
        jobs = [] if (run / "results.json").exists() or not run.is_dir() else sorted(
            (d for d in run.iterdir() if (d / "results.json").is_file()),
            key=lambda d: (not d.name.isdigit(), int(d.name) if d.name.isdigit() else 0, d.name))
        out += jobs or [run]
    return out


def sections(payload: dict) -> list[tuple[str, dict]]:
    """``[(setting, {method: summary})]``: one unnamed setting, or one per entry of ``"runs"``, named by
    its tags (``fake_click_ratio=0.005``, ``defect=thick_cheetah``; a list of edits: by its name)."""
    if "runs" not in payload:
        return [("", payload.get("methods", {}))]
    out = []
    for entry in payload["runs"]:
        tags = {k: v for k, v in entry.items() if k not in ("methods", "supplementary")}
        named = {k: v.get("name", "edits") if isinstance(v, dict) else "edits" if isinstance(v, list) else v
                 for k, v in tags.items()}
        out.append((", ".join(f"{k}={shown(v)}" for k, v in named.items()), entry.get("methods", {})))
    return out


def differences(configs: list[dict]) -> dict[str, list]:
    """``{dotted key: [its value in each run]}`` for the keys whose values differ (``IGNORED`` aside);
    a key a run lacks reads ``<unset>``."""
    flat = [dict(flatten(c or {})) for c in configs]
    keys = sorted(set().union(*flat)) if flat else []
    out = {}
    for key in keys:
        if any(key == k or key.startswith(k + ".") for k in IGNORED):
            continue
        values = [f.get(key, "<unset>") for f in flat]
        if any(json.dumps(v, sort_keys=True, default=str) != json.dumps(values[0], sort_keys=True, default=str)
               for v in values):
            out[key] = values
    return out


def _cell(summary: dict | None, metric: str) -> str:
    if summary is None or f"{metric}_mean" not in summary:
        return "-"
    std = summary.get(f"{metric}_std")
    return f"{summary[f'{metric}_mean']:.3f}" + (f" ± {std:.3f}" if std is not None and metric == "roc_auc" else "")


def compare(runs: list[str | Path]) -> dict:
    """The runs' results side by side: ``{"runs", "labels", "differences", "rows", "table"}`` (``runs``:
    the run directories read, a sweep's expanded into its jobs); ``rows``:
    ``{(setting, method): [its summary in each run, or None]}``; ``table``: the markdown text."""
    runs = expand(runs)
    payloads = [load(r) for r in runs]
    diff = differences([p.get("config", {}) for p in payloads])
    labels = [f"run {i + 1}" for i in range(len(runs))]
    rows: dict[tuple[str, str], list] = {}
    for i, payload in enumerate(payloads):
        for setting, methods in sections(payload):
            for name, summary in methods.items():
                rows.setdefault((setting, name), [None] * len(runs))[i] = summary
    lines = ["### Runs compared", ""]
    for i, (label, run) in enumerate(zip(labels, runs)):
        own = " ".join(f"{k}={shown(values[i])}" for k, values in list(diff.items())[:4])
        own += f" and {len(diff) - 4} more keys" if len(diff) > 4 else ""
        lines.append(f"- {label}: {run}" + (f" ({own})" if own else ""))
    lines.append("")
    if diff:
        lines += ["| config key | " + " | ".join(labels) + " |", "|---|" + "---|" * len(labels)]
        lines += [f"| {k} | " + " | ".join(shown(v) for v in values) + " |" for k, values in diff.items()]
    else:
        lines.append("(the runs' configs differ in no key but run_dir)")
    lines.append("")
    settings = any(setting for setting, _ in rows)
    head = ["method"] + (["setting"] if settings else []) + [f"{label} {m}" for label in labels for _, m in METRICS]
    lines += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for (setting, name), summaries in rows.items():
        cells = [name] + ([setting] if settings else [])
        cells += [_cell(s, metric) for s in summaries for metric, _ in METRICS]
        lines.append("| " + " | ".join(cells) + " |")
    return {"runs": runs, "labels": labels, "differences": diff, "rows": rows, "table": "\n".join(lines)}


def plot(found: dict, path: str | Path) -> Path:
    """``compare.png``: each method's (and setting's) ROC-AUC, mean ± std over its test fleets, a bar per run."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    rows, labels = list(found["rows"].items()), found["labels"]
    width = 0.8 / len(labels)
    fig, ax = plt.subplots(figsize=(max(6.0, 0.9 * len(rows) * max(1, len(labels)) ** 0.5 + 2), 4.5))
    x = np.arange(len(rows))
    for j, label in enumerate(labels):
        own = " ".join(f"{k}={shown(v[j])}" for k, v in found["differences"].items())
        means = [s[j]["roc_auc_mean"] if s[j] and "roc_auc_mean" in s[j] else np.nan for _, s in rows]
        stds = [s[j].get("roc_auc_std", 0.0) if s[j] else 0.0 for _, s in rows]
        ax.bar(x + (j - (len(labels) - 1) / 2) * width, means, width, yerr=stds, capsize=2,
               label=f"{label}" + (f": {own}"[:60] if own else ""))
    ax.set_xticks(x, [name + (f"\n{setting}" if setting else "") for (setting, name), _ in rows], rotation=30,
                  ha="right", fontsize=8)
    ax.axhline(0.5, color="grey", lw=0.8, ls=":")  # chance
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("ROC-AUC (mean ± std over test fleets)")
    ax.set_title("ROC-AUC per method, one bar per run")
    ax.legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
