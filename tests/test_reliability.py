"""A run survives anything: a kill at any instant, a bad config, a damaged file, a diverging body."""

import importlib.util
import json
import os
import subprocess
import sys
import time
import uuid
from pathlib import Path

import hypothesis.strategies as st
import numpy as np
import pytest
from hydra import compose, initialize_config_dir
from hypothesis import given
from sklearn.base import BaseEstimator
from sklearn.ensemble import IsolationForest

from components import registry
from intersad.checkpoint import CheckpointError, load_checkpoint
from intersad.config import ConfigError, validate
from intersad.run import config_changes
from tests.scripts import run_command

ROOT = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "PYTHONWARNINGS": "ignore"}
# Small InterSAD-T runs with every kind of state: a search, the paper loop with a replay buffer,
# its w/o ERM ablation, DDPG, CSV logs. The buffer is read in place on a resume, or (capacity 200 <
# 20 iterations x 16 trajectories) it wraps around and is restored from the checkpoint's copy.
# DDPG runs 8 iterations, so that it updates (from iteration 7, past its 1000 warm-up frames).
SMALL_RUN = ["preset=smoke", "baselines.random=false", "baselines.ablations=[erm]", "test.repeats=2",
             "baselines.ddpg_iterations=8"]
# InterSAD-R and its w/o SEN ablation, each with a replay buffer read in place, two checkpoints each
R_RUN = ["preset=smoke", "test.repeats=2"]
# name -> (recipe, its arguments); the uninterrupted reference of each is run once per distinct pair
CRASH_RUNS = {"in-place replay": ("intersad_t", SMALL_RUN),
              "wrapping replay": ("intersad_t", [*SMALL_RUN, "replay.capacity=200"]),
              "later checkpoints": ("intersad_t", SMALL_RUN), "InterSAD-R": ("intersad_r", R_RUN)}
# (point, n): where each successive process of the interrupted run dies (tests/faults.py); the n-th
# time that process reaches the point, counted from its own start (which resumes what came before)
KILLS = {
    # the paper loop and its ablation take 35 optimiser steps each (5 warm-up iterations of 1, then
    # 2 per iteration), DDPG 10 per updating iteration: step#40 and step#15 die inside DDPG's updates
    "in-place replay": [("objective", 2), ("replace", 3), ("save", 2), ("step", 3), ("step", 24), ("dump", 1),
                        ("step", 30), ("step", 40), ("step", 15), ("probe", 2)],
    # step#27 and step#12: the paper loop killed at iteration ~16, after the buffer wrapped over slots
    # its checkpoint at 10 still holds (from scratch: 5 warm-up iterations of 1 step, then 2 per iteration)
    "wrapping replay": [("objective", 3), ("save", 1), ("step", 27), ("step", 12), ("replace", 2), ("step", 40),
                        ("step", 5), ("probe", 5), ("probe", 1)],
    # every kind of write of a checkpoint after the first: DDPG's third checkpoint before its rename
    # (replace#8), its log of iteration 4; the paper loop's second checkpoint (iteration 20) after its
    # replay storage is dumped (dump#2), before its rename (replace#10, the log rewinds counted), as
    # its iteration is logged (log#5), half-written (save#2); the ablation's second before its rename
    "later checkpoints": [("replace", 8), ("log", 6), ("dump", 2), ("replace", 10), ("log", 5), ("save", 2),
                          ("replace", 13)],
    # InterSAD-R's second checkpoint after its storage dump, before its rename, as iteration 20 is
    # logged, half-written; the ablation's second after its dump and before its rename; the evaluation
    "InterSAD-R": [("dump", 2), ("replace", 8), ("log", 3), ("save", 1), ("dump", 3), ("replace", 6), ("probe", 2)],
}


def _recipe(name):
    spec = importlib.util.spec_from_file_location(f"recipe_{name}", ROOT / "recipes" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _compose(recipe, overrides):
    with initialize_config_dir(str(ROOT / "recipes" / "config" / recipe), version_base=None):
        return compose("config", overrides=["preset=smoke", "run_dir=/nonexistent", *overrides])


# (recipe, override, what the one-line error must say)
BAD = [
    ("intersad_t", "train.batch_size=0", "train.batch_size=0: must be an int >= 2"),
    ("intersad_t", "train.batch_size=64", "train.batch_size=64: must be <= train.num_systems=40"),
    ("intersad_t", "train.iterations=0", "train.iterations=0: must be an int >= 1"),
    ("intersad_t", "train.lr_model=-1", "train.lr_model=-1: must be a finite number > 0"),
    ("intersad_t", "train.seeds=0", "train.seeds=0: must be a count >= 1"),
    ("intersad_t", "train.seeds=[1,1]", "train.seeds=[1, 1]: must be a count >= 1 or a non-empty list of distinct"),
    ("intersad_t", "train.anomaly_ratio=1.0", "train.anomaly_ratio=1.0: must be a finite number >= 0 and < 1"),
    ("intersad_t", "test.anomaly_ratio=1.5", "test.anomaly_ratio=1.5: must be a finite number > 0 and < 1"),
    ("intersad_t", "test.repeats=0", "test.repeats=0: must be an int >= 1"),
    ("intersad_t", "workers=0", "workers=0: must be an int >= 1"),
    ("intersad_t", "proxy.surrogates={iforest:bogus}", "proxy.surrogates={iforest: bogus}: iforest: unknown detector"),
    ("intersad_t", "test.num_systems=0", "test.num_systems=0: must be an int >= 2"),
    ("intersad_t", "test.num_systems=5", "test.num_systems=5 with test.anomaly_ratio=0.1: 0 anomalous systems"),
    ("intersad_t", "test.detector=bogus",
     "test.detector=bogus: unknown detector 'bogus'; short names: ['batch_iforest', 'copod'"),
    ("intersad_t", "test.detector={name:iforest,trees:5}", "test.detector={name: iforest, trees: 5}: got an"),
    ("intersad_t", "test.detector={_target_:no.Such}", "test.detector={_target_: no.Such}: _target_ 'no.Such'"),
    ("intersad_t", "test.detector={name:iforest,n_estimators:-3}", "test.detector={name: iforest, n_estimators: -3}:"
                                                                   " cannot fit it: The 'n_estimators' parameter"),
    ("intersad_t", "model.encoder={name:mlp,depth:deep}", "model.encoder={name: mlp, depth: deep}: cannot build it"),
    ("intersad_t", "baselines.detectors=[iforest,knm]", "baselines.detectors=[iforest, knm]: entry 1: unknown"),
    ("intersad_t", "env.body=octopus", "env.body=octopus: unknown body 'octopus' (field 'body'); shipped: ['ant'"),
    ("intersad_t", "env.body=/no/robot.xml", "env.body=/no/robot.xml: body '/no/robot.xml': no such MJCF file"),
    ("intersad_t", "policy.name=rnn", "policy={name: rnn, hidden: [400, 300]}: unknown policy 'rnn'"),
    ("intersad_t", "test.feature=bogus", "test.feature=bogus: must be one of ['response', 'state', 'trajectory']"),
    ("intersad_t", "test.feature=embedding",
     "test.feature=embedding: must be one of ['response', 'state', 'trajectory']"),
    ("intersad_t", "env.horizon=0", "env.horizon=0: must be an int >= 1"),
    ("intersad_t", "env.reset=random", "env.reset=random: must be one of ['paper', 'dm_control']"),
    ("intersad_t", "env.obs_noise=-0.1", "env.obs_noise=-0.1: must be a finite number >= 0"),
    ("intersad_t", "env.backend=gpu", "env.backend=gpu: must be one of ['fast', 'reference']"),
    ("intersad_t", "model.encoder=rnn", "model.encoder=rnn: unknown encoder 'rnn'; short names: ['gru', 'lstm'"),
    ("intersad_t", "model.decoder=rnn", "model.decoder=rnn: unknown decoder 'rnn'"),
    ("intersad_t", "model.hidden=0", "model.hidden=0: must be an int >= 1"),
    ("intersad_t", "search.elites=0", "search.elites=0: must be an int >= 1"),
    ("intersad_t", "search.mutation_std=0", "search.mutation_std=0: must be a finite number > 0"),
    ("intersad_t", "proxy.radius=[1.1,0.9]", "proxy.radius=[1.1, 0.9]: must be [low, high]"),
    ("intersad_t", "proxy.detectors=[]", "proxy.detectors=[]: must be a list of at least 1 detector(s)"),
    ("intersad_t", "proxy.readers=[iforest,knm]", "proxy.readers=[iforest, knm]: entry 1: unknown detector 'knm'"),
    ("intersad_t", "proxy.readers=iforest", "proxy.readers=iforest: must be a list of at least 1 detector(s)"),
    ("intersad_t", "sen.form=l1", "sen.form=l1: must be one of ['norm', 'variance', 'relative']"),
    ("intersad_t", "baselines.ablations=[dropout]", "baselines.ablations=[dropout]: must be a list of entries"),
    ("intersad_t", "baselines.ddpg=maybe", "baselines.ddpg=maybe: must be true or false"),
    ("intersad_t", "replay.capacity=0", "replay.capacity=0: must be an int >= 1"),
    ("intersad_t", "logger.backend=tensorboard", "logger.backend=tensorboard: must be one of ['wandb', 'csv'"),
    ("intersad_t", "torch_threads=0", "torch_threads=0: must be an int >= 1"),
    ("intersad_r", "train.batch_size=1", "train.batch_size=1: must be an int >= 2"),
    ("intersad_r", "sen.target=x", "sen.target=x: must be one of ['reward', 'embedding']"),
    ("intersad_r", "test.blank_every=-1", "test.blank_every=-1: must be an int >= 0"),
    ("intersad_r", "test.gains=[0.5,0]", "test.gains=[0.5, 0]: must be a list of at least 1 finite number(s) > 0 and"),
    ("intersad_r", "test.gains=[1.5]", "test.gains=[1.5]: must be a list of at least 1 finite number(s) > 0 and <= 1"),
    ("intersad_r", "anomaly.strengths=[]", "anomaly.strengths=[]: must be a list of at least 1 finite number"),
    ("intersad_r", "test.anomaly_ratio=0.001", "test.num_systems=300 with test.anomaly_ratio=0.001: 0 anomalous"),
    ("intersad_r", "env=virtualtaobao", "env.weights_dir: must be given"),
    ("intersad_r", "env=cheetah_reward env.reward_anomaly=offset", "env.reward_anomaly=offset: unknown reward_anomaly"),
    ("intersad_r", "env.simulator=taobao", "env.simulator=taobao: unknown users 'taobao'"),
    ("intersad_r", "env=cheetah_reward ~env.search", "baselines.search: Interpolation key 'env.search' not found"),
]


@pytest.mark.parametrize("recipe,override,message", BAD, ids=[b[1] for b in BAD])
def test_every_bad_config_value_is_refused_naming_its_key(recipe, override, message):
    module = _recipe(recipe)
    cfg = _compose(recipe, override.split())
    with pytest.raises(ConfigError) as error:
        validate(cfg, module.RULES, module.CHECKS)
    assert str(error.value).startswith(message), str(error.value)


@pytest.mark.parametrize("recipe", ["intersad_t", "intersad_r"])
def test_the_shipped_configs_pass_validation(recipe):
    module = _recipe(recipe)
    for preset in ("smoke", "full"):
        validate(_compose(recipe, [f"preset={preset}"]), module.RULES, module.CHECKS)
    if recipe == "intersad_t":  # the default run is Table II's: the ablations (RQ3) only on request
        assert list(_compose(recipe, []).baselines.ablations) == []


def _run(recipe, *args, faults=None, env=ENV):
    cmd = [sys.executable, str(ROOT / "recipes" / f"{recipe}.py"), *args]
    if faults is not None:
        cmd = [sys.executable, str(ROOT / "tests" / "faults.py"), *faults, str(ROOT / "recipes" / f"{recipe}.py"),
               *args]
    return subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _one_line_error(proc, run_dir):
    out, err = proc.communicate(timeout=300)
    errors = [line for line in err.splitlines() if line.startswith("error: ")]
    assert proc.returncode == 2, err[-3000:]
    assert len(errors) == 1 and "Traceback" not in err, err[-3000:]
    assert not (run_dir / "checkpoints").exists()  # refused before anything trained
    return errors[0]


@pytest.mark.slow
def test_a_config_error_is_one_line_and_status_2_before_anything_trains(tmp_path):
    cases = [("intersad_t", ["train.batch_size=0"], "error: train.batch_size=0: must be an int >= 2"),
             ("intersad_t", ["env.defect=thick_walker"], "error: env.defect=thick_walker: defect 'thick_walker' on"),
             ("intersad_t", ["test.defects=[thick_cheetah,damped_knees_walker]"], "no joint named"),
             ("intersad_r", ["sen.target=x"], "error: sen.target=x: must be one of")]
    procs = [(_run(recipe, "preset=smoke", f"run_dir={tmp_path / str(i)}", *args), tmp_path / str(i), message)
             for i, (recipe, args, message) in enumerate(cases)]
    for proc, run_dir, message in procs:
        assert message in _one_line_error(proc, run_dir)


def test_resume_config_changes_ignore_what_cannot_change_results():
    old = {"seed": 0, "train": {"seeds": 1, "batch_size": 32, "log_every": 10}, "model": {"hidden": 32},
           "test": {"repeats": 5}, "progress": True}
    new = {"seed": 1, "train": {"seeds": 4, "batch_size": 32, "log_every": 1}, "model": {"hidden": 64},
           "test": {"repeats": 10}, "progress": False}
    assert config_changes(old, new) == ["model.hidden: 32 -> 64"]
    assert config_changes(old, {**old, "env": {"defect": "x"}}) == ["env.defect: <unset> -> x"]


# ------------------------------------------------------------------------------------------ files
@pytest.mark.slow
def test_a_truncated_or_foreign_checkpoint_is_one_line_naming_the_path(tmp_path):
    bad = tmp_path / "checkpoint.pt"
    bad.write_bytes(b"PK\x03\x04 not really a checkpoint")
    with pytest.raises(CheckpointError, match=f"{bad}: unreadable"):
        load_checkpoint(bad)
    import torch

    torch.save({"weight": torch.zeros(2)}, bad)
    with pytest.raises(CheckpointError, match=f"{bad}: not an InterSAD method checkpoint"):
        load_checkpoint(bad)
    with pytest.raises(CheckpointError, match="no checkpoint file"):
        load_checkpoint(tmp_path / "missing.pt")
    proc = run_command([sys.executable, str(ROOT / "recipes" / "score.py"), str(bad)],
                       cwd=ROOT, env=ENV, timeout=120)
    assert proc.returncode == 2 and proc.stderr.strip().splitlines()[-1].startswith(f"error: {bad}: not an InterSAD")


@pytest.mark.slow
def test_a_checkpoint_that_runs_code_is_refused_by_score_screen_and_a_resume_without_running_it(tmp_path, capsys):
    from components.cli import main as intersad
    from tests.test_checkpoint import RunsCode

    marker = tmp_path / "ran"
    evil = {"format": 2, "body": "cheetah", "config": {}, "builds": {}, "state_dicts": {}, "iteration": 0,
            "payload": RunsCode(marker)}
    checkpoint = tmp_path / "checkpoint.pt"
    import torch

    torch.save(evil, checkpoint)
    score = _recipe("score")
    commands = (lambda: score.main([str(checkpoint)]), lambda: intersad(["screen", str(checkpoint), str(tmp_path)]))
    for command in commands:
        with pytest.raises(SystemExit) as exit_:
            command()
        err = capsys.readouterr().err.strip().splitlines()
        assert exit_.value.code == 2 and len(err) == 1 and "refused, it holds pickled Python objects" in err[0], err
    # a resume: the run's search state swapped for the file (its config.json is the run's own)
    run_dir, args = tmp_path / "run", ["preset=smoke", "baselines.ddpg=false", "baselines.paper_loop=false"]
    proc = _run("intersad_t", *args, f"run_dir={run_dir}", faults=["objective", "1"])
    assert proc.communicate(timeout=300) and proc.returncode == -9
    torch.save(evil, run_dir / "checkpoints" / "intersad_t" / "seed0" / "search.pt")
    line = _one_line_error_after_training(_run("intersad_t", *args, f"run_dir={run_dir}"))
    assert "search.pt: refused, it holds pickled Python objects" in line, line
    assert not marker.exists(), "loading a checkpoint ran the code pickled in it"


# ---------------------------------------------------------------------------------------- crashes
def _results(run_dir):
    payload = json.loads((run_dir / "results.json").read_text())
    payload["config"].pop("run_dir")
    return payload


def _logs(run_dir):
    """Every CSV log; of the loop's timings (wall clock, never the same twice) only the steps logged."""
    def read(path):
        text = path.read_text()
        return [line.split(",")[0] for line in text.splitlines()] if "/time/" in str(path) else text

    logs = {str(p.relative_to(run_dir / "logs")).split("/", 1)[1]: read(p)
            for p in sorted((run_dir / "logs").rglob("*.csv"))}
    assert any("/time/" in name for name in logs)
    return logs


@pytest.fixture(scope="module")
def finished_runs(tmp_path_factory):
    """The uninterrupted runs, started at once beside the interrupted ones the crash test drives."""
    started = {}
    for recipe, args in CRASH_RUNS.values():
        if (recipe, tuple(args)) not in started:
            run_dir = tmp_path_factory.mktemp("uninterrupted")
            started[recipe, tuple(args)] = run_dir, _run(recipe, *args, f"run_dir={run_dir}")
    return {name: started[recipe, tuple(args)] for name, (recipe, args) in CRASH_RUNS.items()}


def _finished(finished_runs, name):
    run_dir, proc = finished_runs[name]
    if proc.returncode is None:
        _, err = proc.communicate(timeout=300)
        assert proc.returncode == 0, err[-3000:]
    return run_dir


@pytest.mark.crash
@pytest.mark.parametrize("name", list(CRASH_RUNS))
def test_a_run_killed_at_any_instant_resumes_to_the_same_results(tmp_path, finished_runs, name):
    recipe, args = CRASH_RUNS[name]
    killed = []
    for point, n in KILLS[name]:
        proc = _run(recipe, *args, f"run_dir={tmp_path}", faults=[point, str(n)])
        _, err = proc.communicate(timeout=300)
        assert proc.returncode in (-9, 0), err[-3000:]
        if proc.returncode == -9:
            killed.append(f"{point}#{n}")
    proc = _run(recipe, *args, f"run_dir={tmp_path}")
    _, err = proc.communicate(timeout=300)
    assert proc.returncode == 0, err[-3000:]
    reference = _finished(finished_runs, name)
    print(f"\n{name}: kill points tried {len(KILLS[name])}, killed there {len(killed)}: {', '.join(killed)}")
    assert len(killed) == len(KILLS[name]), killed  # every point was reached, and the process died there
    assert _results(tmp_path) == _results(reference)
    assert _logs(tmp_path) == _logs(reference)


def _processes_tagged(tag: str) -> list[int]:
    """The processes whose environment holds ``tag`` (a run and everything it started inherit it)."""
    found = []
    for entry in Path("/proc").iterdir():
        try:
            if entry.name.isdigit() and tag.encode() in (entry / "environ").read_bytes():
                found.append(int(entry.name))
        except OSError:  # gone, or not ours to read
            pass
    return found


# two seeds searched side by side on two worker processes; killed as the workers start up, mid-score,
# and as the search hands the finalists to its validators
PARALLEL_RUN = ["preset=smoke", "workers=2", "train.seeds=2", "baselines.paper_loop=false", "baselines.ddpg=false",
                "test.repeats=1"]
PARALLEL_KILLS = [("submit", 1), ("submit", 11), ("objective", 5)]


@pytest.mark.crash
def test_a_run_killed_while_its_workers_score_leaves_no_process_behind_and_resumes_to_the_same_results(tmp_path):
    reference = _run("intersad_t", *PARALLEL_RUN, "workers=1", f"run_dir={tmp_path / 'serial'}")
    for point, n in PARALLEL_KILLS:
        tag = f"INTERSAD_CRASH_TAG={uuid.uuid4().hex}"
        proc = _run("intersad_t", *PARALLEL_RUN, f"run_dir={tmp_path / 'killed'}", faults=[point, str(n)],
                    env={**ENV, tag.split("=")[0]: tag.split("=")[1]})
        _, err = proc.communicate(timeout=300)
        assert proc.returncode == -9, f"{point}#{n} not reached: {err[-3000:]}"
        deadline = time.monotonic() + 5  # a worker notices its run is gone within 0.1 s
        while _processes_tagged(tag) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not _processes_tagged(tag), f"{point}#{n}: processes left behind {_processes_tagged(tag)}"
    for proc in (_run("intersad_t", *PARALLEL_RUN, f"run_dir={tmp_path / 'killed'}"), reference):
        _, err = proc.communicate(timeout=300)
        assert proc.returncode == 0, err[-3000:]
    ours, theirs = _results(tmp_path / "killed"), _results(tmp_path / "serial")
    assert ours.pop("config").pop("workers") == 2 and theirs.pop("config").pop("workers") == 1
    assert ours == theirs  # serial, or parallel and killed three times: the same tables


@pytest.mark.crash
def test_a_resume_with_other_settings_is_refused_listing_them(finished_runs):
    run_dir = _finished(finished_runs, "in-place replay")
    line = _one_line_error_after_training(_run("intersad_t", *SMALL_RUN, f"run_dir={run_dir}", "model.hidden=64"))
    assert "model.hidden: 32 -> 64" in line and str(run_dir) in line, line


@pytest.mark.crash
def test_a_second_run_on_a_directory_in_use_is_refused_naming_the_first_which_runs_on_undisturbed(tmp_path,
                                                                                                   finished_runs):
    release = tmp_path.parent / f"{tmp_path.name}.release"  # the first run waits mid-search until it exists
    first = _run("intersad_t", *SMALL_RUN, f"run_dir={tmp_path}", faults=["hold", "1"],
                 env={**ENV, "INTERSAD_RELEASE": str(release)})
    lock = tmp_path / "run.lock"
    deadline = time.monotonic() + 120
    while not (lock.is_file() and f"process {first.pid} " in lock.read_text()) and time.monotonic() < deadline:
        time.sleep(0.2)
    line = _one_line_error_after_training(_run("intersad_t", *SMALL_RUN, f"run_dir={tmp_path}"))
    release.touch()
    assert f"run_dir={tmp_path}: in use by process {first.pid} " in line, line
    _, err = first.communicate(timeout=300)
    assert first.returncode == 0, err[-3000:]
    reference = _finished(finished_runs, "in-place replay")
    assert _results(tmp_path) == _results(reference) and _logs(tmp_path) == _logs(reference)


def _one_line_error_after_training(proc):
    _, err = proc.communicate(timeout=300)
    errors = [line for line in err.splitlines() if line.startswith("error: ")]
    assert proc.returncode == 2 and len(errors) == 1 and "Traceback" not in err, err[-3000:]
    return errors[0]


# --------------------------------------------------------------------------------- diverging bodies
class _Backwards(BaseEstimator):
    """A detector that ranks the stranger a system looks the lower (PyOD contract)."""

    def fit(self, x):
        self.forest_ = IsolationForest(random_state=0).fit(x)
        self.decision_scores_ = self.decision_function(x)
        return self

    def decision_function(self, x):
        return self.forest_.score_samples(x)  # higher = more normal


def test_systems_that_diverge_are_ranked_first_by_every_method_and_counted():
    from components.detectors import LOF, IForest
    from intersad.defect_edits import Defect, joint_damping
    from intersad.evaluation import Method, evaluate, tables
    from intersad.probes import SharedRandomSequence

    unstable_knee = Defect(joint_damping(["bthigh"], value=-1e4), name="negative_damping")
    methods = [Method(name, lambda r: SharedRandomSequence(10, 6, seed=r), detector, "state")
               for name, detector in (("iforest", IForest()), ("lof", LOF()), ("backwards", _Backwards()))]
    with pytest.warns(UserWarning, match="went unstable"):
        results = evaluate(methods, lambda s: registry.make_fleet("cheetah", num_systems=40, anomaly_ratio=0.25,
                                                         defect=unstable_knee, obs_noise=0.02, seed=s),
                           repeats=2, seed=0, progress=False)
    table = tables(results, methods)["methods"]
    for name, r in results.items():
        labels, scores = r["labels"], r["scores"]
        assert sorted(r["unstable"][0]) == np.flatnonzero(labels).tolist(), name  # the defective ones diverged
        assert scores[labels].min() > scores[~labels].max(), name  # all ranked above every stable system
        assert r["summary"]["roc_auc_mean"] == 1.0, name
        assert table[name]["unstable"] == 2 * 10, name  # 10 per fleet, 2 fleets


@given(st.lists(st.floats(-1e6, 1e6), min_size=2, max_size=30), st.data())
def test_unstable_first_lifts_exactly_the_unstable_above_the_rest_keeping_their_order(scores, data):
    from intersad.evaluation import unstable_first

    scores = np.array(scores)
    unstable = np.array(data.draw(st.lists(st.booleans(), min_size=len(scores), max_size=len(scores))))
    out = unstable_first(scores, unstable)
    np.testing.assert_array_equal(out[~unstable], scores[~unstable])  # stable scores untouched
    if unstable.any() and (~unstable).any():
        assert out[unstable].min() > out[~unstable].max()
    order = np.argsort(scores[unstable], kind="stable")
    assert (np.diff(out[unstable][order]) >= 0).all()  # the unstable keep their own order


# ------------------------------------------------------------------------------------ stored paths
def test_a_relative_stored_path_is_read_from_where_the_run_started(tmp_path):
    score = _recipe("score")
    checkpoint = tmp_path / "runs" / "r1" / "checkpoints" / "intersad_r" / "seed0" / "checkpoint.pt"
    assert score.started_in(checkpoint, "runs/r1") == tmp_path.resolve()
    assert score.started_in(checkpoint, "/abs/r1") is None  # an absolute run_dir says nothing
    config = score.resolve_paths({"env": {"weights_dir": "data/vt"}}, tmp_path)
    assert config["env"]["weights_dir"] == str(tmp_path / "data" / "vt")
