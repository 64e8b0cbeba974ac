"""Start fast, refuse before work, sweep into a directory per job, compare runs side by side."""

import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from benchmarks.calibrate_proxy import next_widths
from components import registry
from intersad.compare import compare, differences, plot, sections
from intersad.config import ConfigError, validate
from intersad.run import config_changes, run_signature, training_view
from intersad.sensitivity import KINDS
from tests.scripts import run_command
from tests.test_screening import write_arm

ROOT = Path(__file__).resolve().parents[1]
ENV = {**{k: v for k, v in os.environ.items() if k != "HYDRA_FULL_ERROR"}, "PYTHONWARNINGS": "ignore"}
HEAVY = ("torch", "torchrl", "tensordict", "mujoco", "dm_control", "components.registry")
WEAK_ELBOW = "[{kind: actuator, field: gear, names: [elbow_motor], scale: 0.5}]"
HEAVY_FOREARM = "[{kind: geom, field: density, names: [lower_geom], scale: 3.0}]"
SMALL = ["preset=smoke", "baselines.ddpg=false", "baselines.paper_loop=false", "test.repeats=1",
         "diagnosis.enabled=false"]


def _recipe(name):
    spec = importlib.util.spec_from_file_location(f"recipe_{name}", ROOT / "recipes" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _compose(recipe, overrides, **kwargs):
    with initialize_config_dir(str(ROOT / "recipes" / "config" / recipe), version_base=None):
        return compose("config", overrides=["preset=smoke", "run_dir=/nonexistent", *overrides], **kwargs)


# what a recipe imports before it refuses a command: the heavy stack stays out
_PROBE = """
import runpy, sys
sys.argv = sys.argv[1:]
code = 0
try:
    runpy.run_path(sys.argv[0], run_name="__main__")
except SystemExit as e:
    code = e.code
print("HEAVY", sorted(m for m in {heavy} if m in sys.modules), "CODE", code)
"""


@pytest.mark.parametrize("recipe,args,message", [
    ("intersad_t", ["--help"], None),
    ("intersad_t", ["train.batch_size=0"], "train.batch_size=0: must be an int >= 2"),
    ("intersad_t", ["foo=1"], "foo=1: no key foo in the config"),
    ("intersad_t", ["body=ROBOT"], "env.defect: must be given for body=robot.xml (a body without a shipped defect)"),
    ("intersad_r", ["train.batch_size=1"], "train.batch_size=1: must be an int >= 2"),
    ("intersad_r", ["--help"], None),
])
def test_help_and_a_plain_mistake_come_before_torch_is_imported(recipe, args, message, tmp_path):
    robot = write_arm(tmp_path / "robot.xml")
    run_dir = [] if args == ["--help"] else [f"run_dir={tmp_path / 'run'}"]
    proc = subprocess.run([sys.executable, "-c", _PROBE.format(heavy=HEAVY), str(ROOT / "recipes" / f"{recipe}.py"),
                           *run_dir, *(a.replace("ROBOT", str(robot)) for a in args)],
                          capture_output=True, text=True, cwd=ROOT, env=ENV, timeout=120)
    heavy = next(line for line in proc.stdout.splitlines() if line.startswith("HEAVY"))
    assert heavy.startswith("HEAVY []"), (heavy, proc.stderr[-2000:])
    if message is None:
        assert heavy.endswith("CODE 0") or heavy.endswith("CODE None"), heavy
        assert "== Config ==" in proc.stdout or "Powered by Hydra" in proc.stdout
    else:
        errors = [line for line in proc.stderr.splitlines() if line.startswith("error: ")]
        assert heavy.endswith("CODE 2") and len(errors) == 1 and errors[0][len("error: "):].startswith(message), \
            proc.stderr[-2000:]
        assert not (tmp_path / "run" / "checkpoints").exists()


def test_the_deferred_rules_are_the_components_own():
    t, r = _recipe("intersad_t"), _recipe("intersad_r")
    for module in (t, r):
        assert set(registry.part_rules()) <= set(module.RULES)  # every part both recipes read is checked
    assert t.KINDS == KINDS  # the proxy's kinds, written out so that the recipe's rules need no torch
    # a shipped body always has a default defect: only a file of the user's needs env.defect given
    assert set(registry.BODIES) <= set(registry.DEFAULT_DEFECT)
    # deferred rules still refuse what the registry refuses, and pass what it passes
    for recipe, module in (("intersad_t", t), ("intersad_r", r)):
        validate(_compose(recipe, []), module.RULES, module.CHECKS)
        with pytest.raises(ConfigError, match="model.encoder=rnn: unknown encoder 'rnn'"):
            validate(_compose(recipe, ["model.encoder=rnn"]), module.RULES, module.CHECKS)


def test_a_body_of_ones_own_needs_a_defect_where_its_fleets_carry_one(tmp_path):
    module, robot = _recipe("intersad_t"), write_arm(tmp_path / "robot.xml")
    body = ["body=mjcf", f"env.body={robot}", "body.name=robot"]

    def problem(*overrides):
        try:
            validate(_compose("intersad_t", [*body, *overrides]), module.RULES, module.CHECKS)
        except ConfigError as e:
            return str(e)

    assert problem().startswith("env.defect: must be given for body=robot.xml")
    assert "names: [shoulder_motor]" in problem()  # the hint names the file's own actuator
    assert problem(f"env.defect={WEAK_ELBOW}") is None
    assert problem(f"test.defects=[{{name: weak, edits: {WEAK_ELBOW}}}]") is None  # the test fleets' named
    assert "train.anomaly_ratio > 0" in problem(f"test.defects=[{{name: weak, edits: {WEAK_ELBOW}}}]",
                                                 "train.anomaly_ratio=0.1")
    assert "env.tolerance > 0" in problem(f"test.defects=[{{name: weak, edits: {WEAK_ELBOW}}}]", "env.tolerance=0.1")
    assert problem("test.defects=[null]").startswith("test.defects=[None]: entry 0 is null")
    assert module.defect_given(_compose("intersad_t", [])) is None  # a shipped body: its default defect


def test_env_defect_is_free_to_change_where_no_training_fleet_reads_it():
    config = {"run_dir": "a", "env": {"defect": None, "tolerance": 0.0, "horizon": 10},
              "train": {"anomaly_ratio": 0.0}, "model": {"hidden": 8}}
    other = {**config, "env": {**config["env"], "defect": [{"kind": "geom", "scale": 2.0}]}}
    assert run_signature(other) == run_signature(config)  # as a run with the default defect signs
    assert config_changes(training_view(config), training_view(other)) == []
    for changed in ({"train": {"anomaly_ratio": 0.1}}, {"env": {**other["env"], "tolerance": 0.05}}):
        spread = {**other, **changed}
        plain = {**spread, "env": {**spread["env"], "defect": None}}
        assert run_signature(spread) != run_signature(plain)  # the training fleet carries it: not free
        assert "env.defect" in " ".join(config_changes(training_view(plain), training_view(spread)))
    assert run_signature({**config, "model": {"hidden": 9}}) != run_signature(config)


def test_a_sweep_gives_each_job_a_run_dir_of_its_own():
    for recipe in ("intersad_t", "intersad_r"):
        cfg = _compose(recipe, ["run_dir=/x/sweep"], return_hydra_config=True)
        sweep = OmegaConf.to_container(cfg.hydra.sweep, resolve=False)
        assert cfg.hydra.sweep.dir == "/x/sweep" and sweep["subdir"] == "${hydra.job.num}"
        assert cfg.hydra.run.dir == "/x/sweep"  # a single run: run_dir itself


def _results(path: Path, config: dict, payload: dict) -> Path:
    path.mkdir(parents=True)
    (path / "results.json").write_text(json.dumps({**payload, "config": config}))
    return path


def _summary(auc):
    return {"roc_auc_mean": auc, "roc_auc_std": 0.01, "ap_mean": auc / 2, "ap_std": 0.0, "precision_at_n_mean": 0.3}


def test_compare_reads_both_layouts_and_names_what_differs(tmp_path):
    config = {"run_dir": "x", "seed": 0, "env": {"name": "synthetic", "horizon": 10}, "sen": {"form": "relative"}}
    runs = [_results(tmp_path / str(i), {**config, "run_dir": str(i), "sen": {"form": form}},
                     {"runs": [{"fake_click_ratio": a, "methods": {"InterSAD-R": _summary(0.6 + a + i / 10),
                                                                   "RRA": _summary(0.5)}} for a in (0.005, 0.01)]})
            for i, form in enumerate(("relative", "variance"))]
    found = compare(runs)
    assert found["differences"] == {"sen.form": ["relative", "variance"]}  # run_dir aside
    table = found["table"]
    assert "| sen.form | relative | variance |" in table
    assert "| InterSAD-R | fake_click_ratio=0.005 | 0.605 ± 0.010 | 0.302 | 0.300 | 0.705 ± 0.010 |" in table
    assert "fake_click_ratio=0.01" in table and "run 2 ROC-AUC" in table
    assert plot(found, tmp_path / "compare.png").stat().st_size > 0
    (tmp_path / "multirun.yaml").write_text("")  # a sweep's directory: its jobs, in job order
    assert compare([tmp_path])["runs"] == runs and compare([runs[1], runs[0]])["labels"] == ["run 1", "run 2"]
    named = {"runs": [{"defect": {"name": "weak", "edits": []}, "obs_noise": 0.02, "methods": {}}]}
    assert sections(named)[0][0] == "defect=weak, obs_noise=0.02"
    assert differences([{"a": 1}, {"a": 1, "b": 2}]) == {"b": ["<unset>", 2]}
    with pytest.raises(ConfigError, match="no results.json"):
        compare([tmp_path / "nowhere"])


def test_calibration_says_where_to_look_when_no_width_brackets_the_target():
    assert next_widths(0.7, {1: 0.8, 4: 0.9}) == ("narrower", [0.25, 0.5, 1])
    assert next_widths(0.7, {0.5: 0.55, 2: 0.6}) == ("wider", [2, 4, 8])


def _run(*args, timeout=400):
    return run_command([str(a) for a in args], cwd=ROOT, env=ENV, timeout=timeout)


@pytest.mark.slow
def test_a_refused_body_then_the_corrected_command_then_another_test_defect_in_one_run_dir(tmp_path):
    robot = write_arm(tmp_path / "robot.xml")
    common = [sys.executable, ROOT / "recipes" / "intersad_t.py", f"body={robot}", *SMALL, "baselines.random=false",
              f"run_dir={tmp_path / 'run'}"]
    refused = _run(*common)
    assert refused.returncode == 2 and "error: env.defect: must be given for body=robot.xml" in refused.stderr
    assert not (tmp_path / "run" / "checkpoints").exists()
    first = _run(*common, f"env.defect={WEAK_ELBOW}")
    assert first.returncode == 0, first.stderr[-3000:]
    search = tmp_path / "run" / "checkpoints" / "intersad_t" / "seed0" / "search.pt"
    searched = search.stat().st_mtime_ns
    # the test defect changed: no training fleet reads it (train.anomaly_ratio=0), so the run resumes
    second = _run(*common, f"env.defect={HEAVY_FOREARM}")
    assert second.returncode == 0, second.stderr[-3000:]
    assert search.stat().st_mtime_ns == searched  # the search was not run again
    assert json.loads((tmp_path / "run" / "results.json").read_text())["config"]["env"]["defect"][0]["kind"] == "geom"


@pytest.mark.slow
def test_a_sweep_runs_each_job_in_its_own_dir_and_compare_puts_them_side_by_side(tmp_path):
    sweep = tmp_path / "sweep"
    proc = _run(sys.executable, ROOT / "recipes" / "intersad_t.py", "-m", *SMALL, "env.horizon=5,6",
                f"hydra.sweep.dir={sweep}", timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    jobs = [sweep / "0", sweep / "1"]
    for job, horizon in zip(jobs, (5, 6)):
        config = json.loads((job / "results.json").read_text())["config"]
        assert config["run_dir"] == str(job) and config["env"]["horizon"] == horizon
        assert (job / "checkpoints" / "intersad_t" / "seed0" / "search.pt").exists()
    out = _run(Path(sys.executable).with_name("intersad"), "compare", *jobs)
    assert out.returncode == 0, out.stderr[-3000:]
    assert "| env.horizon | 5 | 6 |" in out.stdout
    assert f"run 1: {jobs[0]} (env.horizon=5)" in out.stdout and f"run 2: {jobs[1]} (env.horizon=6)" in out.stdout
    row = next(line for line in out.stdout.splitlines() if line.startswith("| InterSAD-T |"))
    assert row.count("±") == 2  # a ROC-AUC for each run
    assert "run 2 ROC-AUC" in out.stdout and (sweep / "compare.png").stat().st_size > 0
    missing = _run(Path(sys.executable).with_name("intersad"), "compare", jobs[0], tmp_path / "none")
    assert missing.returncode == 2 and f"error: {tmp_path / 'none'}: no results.json" in missing.stderr
