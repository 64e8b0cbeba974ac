"""Figures as Ray sweeps of recipe runs: assembled from the runs complete; a killed task reruns alone."""

import importlib.util
import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir

from intersad.sweep import Task, run_sweep
from tests.scripts import run_command

ROOT = Path(__file__).resolve().parents[1]
RECIPE = ["preset=smoke", "test.repeats=1"]  # what every task passes to intersad_t.py
TINY = ["figure=rq5_T", "rq5_T.horizons=[1,2]", "recipe=[" + ",".join(f'"{o}"' for o in RECIPE) + "]",
        "progress=false", "ray.num_cpus=2"]


def figures_module():
    spec = importlib.util.spec_from_file_location("recipe_figures", ROOT / "recipes" / "figures.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def make_figure(run_dir: Path, *extra) -> subprocess.CompletedProcess:
    return run_command([sys.executable, str(ROOT / "recipes" / "figures.py"), *TINY, f"run_dir={run_dir}", *extra],
                       timeout=900, cwd=ROOT)


@pytest.mark.slow
def test_a_sweep_assembles_its_runs_and_a_killed_task_reruns_alone(tmp_path):
    whole = make_figure(tmp_path / "whole")
    assert whole.returncode == 0, whole.stderr[-3000:]
    figure = json.loads((tmp_path / "whole" / "rq5_T.json").read_text())
    assert (tmp_path / "whole" / "rq5_T.png").stat().st_size > 0
    assert all(t["complete"] for t in figure["tasks"].values()) and set(figure["tasks"]) == {"T1", "T2"}
    for name, T in (("T1", 1), ("T2", 2)):  # each point is its run's table, unchanged
        results = json.loads((tmp_path / "whole" / "tasks" / name / "results.json").read_text())
        assert results["config"]["env"]["horizon"] == T and "methods" in results  # the recipe's own layout
        mine = {p["method"]: p for p in figure["points"] if p["x"] == T}
        assert set(mine) == set(results["methods"]) >= {"InterSAD-T", "RS-selected", "RS-iForest"}
        assert all(mine[m]["roc_auc_mean"] == e["roc_auc_mean"] for m, e in results["methods"].items())

    # the same sweep, T2 killed in the middle of its probe search (SIGKILL), then the same command again
    # (T1 done already: copied, so that only T2 runs again)
    shutil.copytree(tmp_path / "whole" / "tasks" / "T1", tmp_path / "killed" / "tasks" / "T1")
    module = figures_module()
    with initialize_config_dir(str(ROOT / "recipes" / "config" / "figures"), version_base=None):
        cfg = compose("config", overrides=[o for o in TINY if o != "progress=false"] + ["run_dir=/x"])
    (_, overrides), = [t for t in module.tasks_of(cfg) if t[0] == "T2"]
    args = ("objective", "2", module.RECIPE, f"body={cfg.body}", *module.COMMON, *RECIPE, *overrides)
    killed = Task("T2", str(ROOT / "tests" / "faults.py"), args, tmp_path / "killed" / "tasks" / "T2")
    codes = run_sweep([killed], num_cpus=1, progress=False)
    assert codes["T2"] != 0 and not killed.done and any(killed.run_dir.rglob("search.pt"))
    again = make_figure(tmp_path / "killed")
    assert again.returncode == 0, again.stderr[-3000:]
    rerun = json.loads((tmp_path / "killed" / "rq5_T.json").read_text())
    assert rerun["points"] == figure["points"]  # as if it had never been killed
    assert (tmp_path / "killed" / "tasks" / "T2.log").read_text().count("results: ") == 1
    assert not (tmp_path / "killed" / "tasks" / "T1.log").exists()  # a task done is not run again


@pytest.mark.slow
def test_a_failed_task_leaves_the_figure_incomplete_and_says_how_to_finish(tmp_path):
    proc = make_figure(tmp_path / "f", 'recipe=["preset=smoke","train.batch_size=0"]', "rq5_T.horizons=[1,2]")
    errors = [line for line in proc.stderr.splitlines() if line.startswith("error: ")]
    assert proc.returncode == 2 and len(errors) == 1, proc.stderr[-3000:]
    assert "tasks not complete: T1 (status 2" in errors[0] and f"run_dir={tmp_path / 'f'}" in errors[0]
    assert "train.batch_size=0: must be an int >= 2" in (tmp_path / "f" / "tasks" / "T1.log").read_text()
    assert json.loads((tmp_path / "f" / "rq5_T.json").read_text())["points"] == []


def test_tasks_need_unique_names(tmp_path):
    with pytest.raises(ValueError, match="unique"):
        run_sweep([Task("a", "x.py", (), tmp_path / "a"), Task("a", "x.py", (), tmp_path / "b")])


def test_the_detectability_curve_marks_where_each_method_reaches_point_nine():
    crossing = figures_module().crossing
    assert crossing([0, 5, 10], [0.5, 0.8, 1.0]) == pytest.approx(7.5)
    assert crossing([0, 5], [0.95, 1.0]) == 0 and crossing([0, 5], [0.5, 0.6]) is None


@pytest.mark.slow
def test_learning_curves_evaluate_one_trainings_snapshots(tmp_path):
    snap = ["figure=rq3", "snapshots.every=10", "snapshots.repeats=1"]
    first = make_figure(tmp_path, *snap)
    assert first.returncode == 0, first.stderr[-3000:]
    rq3 = json.loads((tmp_path / "rq3.json").read_text())
    methods = {p["method"] for p in rq3["points"]}
    curves = {m: sorted(p["x"] for p in rq3["points"] if p["method"] == m) for m in methods}
    assert curves == {m: [0, 10, 20] for m in ("InterSAD-T (paper loop)", "InterSAD-T w/o SEN",
                                                       "InterSAD-T w/o ERM")}
    # RQ2 reads the same training (its task is done: nothing retrains) and adds each snapshot's spread
    rq2_run = make_figure(tmp_path, "figure=rq2", "snapshots.every=10", "snapshots.repeats=1")
    assert rq2_run.returncode == 0, rq2_run.stderr[-2000:]
    assert (tmp_path / "tasks" / "train.log").read_text().count("results: ") == 1
    rq2 = json.loads((tmp_path / "rq2.json").read_text())["points"]
    assert [p["x"] for p in rq2] == [0, 10, 20] and all(p["spread"] >= 0 for p in rq2)
    paper = [p for p in rq3["points"] if p["method"] == "InterSAD-T (paper loop)"]
    assert [p["roc_auc_mean"] for p in rq2] == [p["roc_auc_mean"] for p in paper]  # the same snapshots, same fleets
    # a killed evaluation resumes: scores already cached are kept, the missing one computed again alike
    cache = json.loads((tmp_path / "rq3_snapshots.json").read_text())
    dropped = sorted(cache)[3]
    (tmp_path / "rq3_snapshots.json").write_text(json.dumps({k: v for k, v in cache.items() if k != dropped}))
    assert make_figure(tmp_path, *snap).returncode == 0
    assert json.loads((tmp_path / "rq3.json").read_text())["points"] == rq3["points"]
