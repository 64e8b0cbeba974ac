"""The paper's figures and a detectability curve, one command each, their runs a Ray sweep.

    python recipes/figures.py figure=rq2 body=cheetah            # embedding spread against ROC-AUC, over training
    python recipes/figures.py figure=rq3 body=walker             # ablation learning curves (ROC-AUC, iteration)
    python recipes/figures.py figure=rq4 body=cheetah            # ROC-AUC against observation noise
    python recipes/figures.py figure=rq5_T body=cheetah          # ... against the probe length T = 1..10
    python recipes/figures.py figure=rq5_D body=cheetah          # ... against the embedding size D
    python recipes/figures.py figure=detectability body=walker   # ... against the defect's strength
    python recipes/figures.py figure=rq5_T ray.address=auto      # the sweep on a running Ray cluster

A figure is a set of ordinary ``intersad_t.py`` runs (tasks), each in ``run_dir/tasks/<name>/`` with
its log beside it, run as Ray tasks (``intersad/sweep.py``); a figure that needs one trained probe
only at several test settings is one run (RQ4 tests one training at every noise level, the
detectability curve at every strength; RQ2 and RQ3 evaluate the weight snapshots of one training,
``train.snapshot_every``, here, caching each snapshot's scores so that a killed evaluation
resumes). It writes ``run_dir/<figure>.png`` and ``<figure>.json``
(every point: setting, method, ROC-AUC mean and std over the test repeats and seeds). The same
``run_dir=`` again reruns only the tasks that did not finish, each resuming from its checkpoints;
the figure is drawn from the tasks complete. ``recipe=[...]`` passes overrides to every task
(``'recipe=["preset=smoke"]'``, ``'recipe=["train.seeds=4"]'``: quoted, as Hydra reads ``=`` in a list).
"""

import json
import sys
from pathlib import Path

import hydra
import matplotlib
import mujoco
import torch
from omegaconf import DictConfig, OmegaConf
from torchrl import timeit

from components import registry
from intersad.checkpoint import load_checkpoint
from intersad.config import ConfigError, boolean, choice, integer, numbers, one_line_errors, optional, text, validate
from intersad.evaluation import Method, evaluate, probe
from intersad.features import features
from intersad.run import slug
from intersad.sweep import Task, run_sweep

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

RECIPE = str(Path(__file__).with_name("intersad_t.py"))
RULES = {
    "figure": choice("rq2", "rq3", "rq4", "rq5_T", "rq5_D", "detectability"), "body": choice(*registry.BODIES),
    "snapshots.every": integer(min=1), "snapshots.repeats": integer(min=1), "snapshots.normal": integer(min=2),
    "run_dir": text, "progress": boolean, "ray.address": optional(text), "ray.num_cpus": optional(integer(min=1)),
    "rq4.obs_noise": numbers(min_len=2, min=0), "rq5_T.horizons": numbers(min_len=2, min=1),
    "rq5_D.embed_sizes": numbers(min_len=2, min=1), "rq5_D.horizon": integer(min=1),
    "detectability.radius": numbers(min_len=2, min=0), "detectability.gear": numbers(min_len=2, min=0),
}
# every task: quiet, CSV logs, one physics thread (a sweep runs one task per core)
# every task: no diagnosis (a figure reads the tables only)
COMMON = ("progress=false", "logger.backend=csv", "env.nthread=1", "diagnosis.enabled=false")


def _list(values) -> str:
    return "[" + ",".join(str(v) for v in values) + "]"


def _edit(kind: str, field: str, names, scale: float) -> str:
    return f"[{{kind:{kind},field:{field},names:{_list(names)},scale:{scale}}}]"


def strength_defects(body: str, cfg) -> dict[str, list[tuple[float, str]]]:
    """Per panel, (strength in %, defect) pairs: the body's shipped thick limbs scaled up, all its gears down."""
    thick = registry.DEFECTS[registry.DEFAULT_DEFECT[body]].edits[0].names
    model = registry.body(body).spec().compile()
    motors = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_ACTUATOR, i) for i in range(model.nu)]
    return {"thicker limbs (radius +%)": [(round(100 * (s - 1), 2), _edit("geom", "radius", thick, s))
                                          for s in cfg.detectability.radius],
            "weaker actuators (gear -%)": [(round(100 * (1 - s), 2), _edit("actuator", "gear", motors, s))
                                           for s in cfg.detectability.gear]}


def tasks_of(cfg) -> list[tuple[str, list[str]]]:
    """The figure's recipe runs: (name, overrides)."""
    fast = ["baselines.ddpg=false", "baselines.paper_loop=false"]
    if cfg.figure in ("rq2", "rq3"):  # one training of the paper loop and its ablations, snapshots on the way
        return [("train", [f"train.snapshot_every={cfg.snapshots.every}", "baselines.random=false",
                           "baselines.ddpg=false", "baselines.ablations=[sen,erm]"])]
    if cfg.figure == "rq4":  # one training, every noise level at test; the paper loop's embedding scored too
        return [("noise", [f"test.obs_noise={_list(cfg.rq4.obs_noise)}", "test.embedding=true", "baselines.ddpg=false",
                           "baselines.ablations=[]"])]
    if cfg.figure == "rq5_T":
        return [(f"T{t}", [f"env.horizon={t}", *fast]) for t in cfg.rq5_T.horizons]
    if cfg.figure == "rq5_D":  # D = T x d: the paper loop's encoder
        return [(f"D{d}", [f"env.horizon={cfg.rq5_D.horizon}", f"model.embed_dim={d // cfg.rq5_D.horizon}",
                           "baselines.random=false", "baselines.ddpg=false", "baselines.ablations=[]",
                           "test.embedding=true"]) for d in cfg.rq5_D.embed_sizes]
    defects = [d for pairs in strength_defects(cfg.body, cfg).values() for _, d in pairs]
    return [("strengths", ["test.defects=[" + ",".join(defects) + "]", *fast])]


def _row(panel, x, method, entry, task):
    return {"panel": panel, "x": x, "method": method, "roc_auc_mean": entry["roc_auc_mean"],
            "roc_auc_std": entry["roc_auc_std"], "ap_mean": entry["ap_mean"], "task": task}


def _rows(panel, x, table, task):
    rows = [_row(panel, x, m, e, task) for m, e in table["methods"].items()]
    return rows + [_row(panel, x, m, e, task) for m, e in table["supplementary"].items() if m.endswith("[embedding]")]


def embedding_spread(fleet, policy, encoder) -> float:
    """How differently normal systems look to the encoder under ``policy``: the across-system variance of
    their embeddings, averaged over its coordinates (what SEN's variance form minimises)."""
    fleet.set_seed(0)
    return float(features(probe(fleet, policy), kind="embedding", encoder=encoder).var(0).mean())


def snapshot_points(cfg, task: Task) -> list[dict]:
    """RQ2 / RQ3: each weight snapshot of the task's paper loop (RQ3: and its ablations) on
    ``snapshots.repeats`` test fleets of the run's protocol; RQ2 adds the normal systems' embedding spread."""
    results, cache_path = task.results(), task.run_dir.parent.parent / f"{cfg.figure}_snapshots.json"
    config, cache = results["config"], (json.loads(cache_path.read_text()) if cache_path.exists() else {})
    env, test = config["env"], config["test"]
    names = [m for m in results["methods"] if m.startswith("InterSAD-T") and m != "InterSAD-T"]
    names = names[:1] if cfg.figure == "rq2" else names  # the paper loop alone, or with its ablations
    detector = registry.build("detector", test["detector"])

    def test_fleet(seed):
        return registry.make_fleet(env, num_systems=test["num_systems"], anomaly_ratio=test["anomaly_ratio"], seed=seed)

    normal = registry.make_fleet(env, num_systems=cfg.snapshots.normal, anomaly_ratio=0.0, seed=test["seed"] - 1)
    points = []
    for name in names:
        for seed_dir in sorted((task.run_dir / "checkpoints" / slug(name)).glob("seed*")):
            state = load_checkpoint(seed_dir / "checkpoint.pt")
            modules = registry.restore(state)
            policy, encoder = modules["policy"], modules["model_loss.encoder"]
            prefix = state["builds"]["model_loss.encoder"]["weights"]  # where its weights lie in the loss's
            for path in sorted((seed_dir / "snapshots").glob("*.pt")):
                key = f"{name}|{seed_dir.name}|{path.stem}"
                if key not in cache:
                    snapshot = torch.load(path, weights_only=True)
                    policy.load_state_dict(snapshot["policy"])
                    encoder.load_state_dict({k.removeprefix(prefix): v for k, v in snapshot["model_loss"].items()
                                             if k.startswith(prefix)})
                    method = Method(name, policy, detector, test["feature"])
                    entry = evaluate([method], test_fleet, repeats=cfg.snapshots.repeats, seed=test["seed"],
                                     progress=False)[name]["summary"]
                    cache[key] = {k: entry[k] for k in ("roc_auc_mean", "roc_auc_std", "ap_mean")}
                    if cfg.figure == "rq2":
                        cache[key]["spread"] = embedding_spread(normal, policy, encoder)
                    cache_path.write_text(json.dumps(cache))
                points.append({"panel": "", "x": int(path.stem), "method": name, **cache[key], "task": seed_dir.name})
    return points


def points_of(cfg, done: dict[str, dict], tasks: list[Task]) -> list[dict]:
    """Every point of the figure, from the results of the tasks complete."""
    if cfg.figure in ("rq2", "rq3"):
        return [p for t in tasks if t.done for p in snapshot_points(cfg, t)]
    if cfg.figure == "rq4":
        return [p for r in done.get("noise", {}).get("runs", []) for p in _rows("", r["obs_noise"], r, "noise")]
    if cfg.figure in ("rq5_T", "rq5_D"):
        return [p for name, r in done.items() for p in _rows("", int(name[1:]), r, name)]  # "T7" -> 7, "D160"
    runs = iter(done.get("strengths", {}).get("runs", []))  # in the order of test.defects
    return [p for panel, pairs in strength_defects(cfg.body, cfg).items() for strength, _ in pairs
            for p in _rows(panel, strength, next(runs), "strengths")] if "strengths" in done else []


def crossing(xs, ys, level=0.9):
    """The first x where the curve (linearly interpolated) reaches ``level``; None if it never does."""
    for (x0, y0), (x1, y1) in zip(zip(xs, ys), zip(xs[1:], ys[1:])):
        if y0 >= level:
            return x0
        if y1 >= level:
            return x0 + (x1 - x0) * (level - y0) / (y1 - y0)
    return xs[-1] if ys and ys[-1] >= level else None


LABELS = {"rq3": "training iteration", "rq4": "observation noise sigma", "rq5_T": "probe length T",
          "rq5_D": "embedding size D = T x d"}


BEST_RS = "best RS baseline (per strength)"


def curves(cfg, points) -> dict[str, dict[str, list[dict]]]:
    """Per panel, the curves drawn: every method but the per-system random rows (in the JSON); the
    detectability figure draws InterSAD-T, RS-selected and, at each strength, the best of the RS rows."""
    out = {}
    for panel in dict.fromkeys(p["panel"] for p in points):
        mine = [p for p in points if p["panel"] == panel]
        methods = list(dict.fromkeys(p["method"] for p in mine))
        if cfg.figure == "detectability":
            rs = [p for p in mine if p["method"].startswith("RS-") and p["method"] != "RS-selected"]
            best = [max((p for p in rs if p["x"] == x), key=lambda p: p["roc_auc_mean"])
                    for x in sorted({p["x"] for p in rs})]
            methods = [m for m in ("InterSAD-T", "RS-selected") if m in methods]
            out[panel] = {m: sorted((p for p in mine if p["method"] == m), key=lambda p: p["x"]) for m in methods}
            out[panel][BEST_RS] = best
        else:
            out[panel] = {m: sorted((p for p in mine if p["method"] == m), key=lambda p: p["x"]) for m in methods}
    return out


def plot(cfg, points, path: Path) -> dict:
    """The figure's PNG; returns, for the detectability curve, where each method reaches ROC-AUC .9."""
    if cfg.figure == "rq2":
        return plot_trajectory(cfg, points, path)
    drawn = curves(cfg, points)
    fig, axes = plt.subplots(1, len(drawn), figsize=(5.5 * len(drawn), 4), squeeze=False)
    reaches = {}
    for ax, (panel, lines) in zip(axes[0], drawn.items()):
        for method, mine in lines.items():
            xs, ys = [p["x"] for p in mine], [p["roc_auc_mean"] for p in mine]
            label = method if method != BEST_RS else f"{method}: " + ", ".join(dict.fromkeys(p["method"] for p in mine))
            line = ax.errorbar(xs, ys, yerr=[p["roc_auc_std"] for p in mine], marker="o", ms=4, capsize=3,
                               label=label)
            if cfg.figure == "detectability":
                at = crossing(xs, ys)
                reaches.setdefault(panel, {})[method] = at
                if at is not None:
                    ax.axvline(at, ls=":", color=line[0].get_color())
        if cfg.figure == "detectability":
            ax.axhline(0.9, ls="--", color="grey", lw=0.8)
        ax.set_xlabel(panel or LABELS[cfg.figure])
        ax.set_ylabel("ROC-AUC")
        ax.set_ylim(min([0.4] + [p["roc_auc_mean"] - p["roc_auc_std"] - 0.02 for p in points]), 1.02)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.suptitle(f"{cfg.figure} on {cfg.body}: mean +- std over test fleets"
                 + ("; dotted: where ROC-AUC reaches .9" if cfg.figure == "detectability" else ""), fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return reaches


def plot_trajectory(cfg, points, path: Path) -> dict:
    """RQ2: ROC-AUC against the normal systems' embedding spread, one point per snapshot, in training order."""
    fig, ax = plt.subplots(figsize=(6, 4.2))
    for method in dict.fromkeys(p["method"] for p in points):
        mine = sorted((p for p in points if p["method"] == method), key=lambda p: p["x"])
        xs, ys = [p["spread"] for p in mine], [p["roc_auc_mean"] for p in mine]
        ax.plot(xs, ys, "-", color="grey", lw=0.8, zorder=1)
        ax.errorbar(xs, ys, yerr=[p["roc_auc_std"] for p in mine], fmt="none", ecolor="lightgrey", zorder=1)
        dots = ax.scatter(xs, ys, c=[p["x"] for p in mine], cmap="viridis", s=22, zorder=2)
        ax.annotate("start", (xs[0], ys[0]), fontsize=8)
        ax.annotate("end", (xs[-1], ys[-1]), fontsize=8)
    fig.colorbar(dots, ax=ax, label="training iteration")
    ax.set_xscale("log")
    ax.set_xlabel("embedding spread of normal systems (log)")
    ax.set_ylabel("ROC-AUC")
    ax.set_title(f"rq2 on {cfg.body}: the paper loop's training trajectory", fontsize=10)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return {}


@hydra.main(config_path="config/figures", config_name="config", version_base=None)
@one_line_errors
def main(cfg: DictConfig) -> None:
    validate(cfg, RULES)
    out = Path(cfg.run_dir)
    recipe = [f"body={cfg.body}", *COMMON, *cfg.recipe]
    tasks = [Task(name, RECIPE, (*recipe, *overrides), out / "tasks" / name) for name, overrides in tasks_of(cfg)]
    clock = timeit("figures").start()
    codes = run_sweep(tasks, address=cfg.ray.address, num_cpus=cfg.ray.num_cpus, progress=cfg.progress)
    done = {t.name: t.results() for t in tasks if t.done}
    points = points_of(cfg, done, tasks)
    reaches = plot(cfg, points, out / f"{cfg.figure}.png") if points else {}
    payload = {"figure": cfg.figure, "body": cfg.body, "points": points, "reaches_0.9": reaches,
               "tasks": {t.name: {"run_dir": str(t.run_dir), "complete": t.done} for t in tasks},
               "wall_s_this_call": round(clock.elapsed(), 1), "config": OmegaConf.to_container(cfg, resolve=True)}
    (out / f"{cfg.figure}.json").write_text(json.dumps(payload, indent=2))
    print(f"{cfg.figure}: {len(points)} points from {len(done)}/{len(tasks)} tasks -> {out / (cfg.figure + '.png')}")
    missing = [t for t in tasks if not t.done]
    if missing:
        logs = ", ".join(f"{t.name} (status {codes.get(t.name)}, log {t.run_dir}.log)" for t in missing)
        raise ConfigError(f"tasks not complete: {logs}; the same command with run_dir={out} reruns them")


if __name__ == "__main__":
    sys.exit(main())
