"""End to end: both recipes' smoke presets, config errors, resuming, checkpoints, loggers."""

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from hydra import compose, initialize_config_dir
from hydra.errors import ConfigCompositionException

from components import registry
from components.cli import checkpoint_method
from components.encoders import LSTMSeq, make_decoder, make_encoder
from components.policies import make_policy
from intersad import keys
from intersad.checkpoint import BodyMismatchError, Checkpointer, atomic_save, load_checkpoint
from intersad.config import ConfigError
from intersad.losses import ReconstructionLoss, SENLoss
from intersad.probes import BlankPages
from intersad.replay import make_trajectory_buffer
from intersad.training import TrainSchedule, train
from tests.scripts import run_command

ROOT = Path(__file__).resolve().parents[1]
T_METHODS = {"InterSAD-T", "RS-selected", "RS-iForest", "RS-LOF", "RS-OCSVM", "RS-kNN", "DDPG-iForest",
             "InterSAD-T (paper loop)", "InterSAD-T (paper loop, proxy-selected)", "InterSAD-T w/o SEN",
             "InterSAD-T w/o ERM"}
R_METHODS = {"InterSAD-R", "RR-iForest", "RR-LOF", "RR-OCSVM", "RRA", "InterSAD-R w/o SEN"}
SUMMARY = {"roc_auc_mean", "roc_auc_std", "ap_mean", "ap_std"}


def run_recipe(name, *overrides, timeout=240):
    env = {**os.environ, "PYTHONWARNINGS": "ignore"}
    proc = run_command([sys.executable, str(ROOT / "recipes" / name), *overrides],
                       timeout=timeout, cwd=ROOT, env=env)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return proc


def check_summary(methods, expected):
    assert set(methods) == expected
    for name, s in methods.items():
        assert SUMMARY <= set(s), name
        assert 0.0 <= s["roc_auc_mean"] <= 1.0 and s["roc_auc_std"] >= 0.0, (name, s)
        assert 0.0 <= s["ap_mean"] <= 1.0, (name, s)


@pytest.mark.slow
def test_intersad_t_smoke(tmp_path):
    proc = run_recipe("intersad_t.py", "preset=smoke", f"run_dir={tmp_path}", "train.seeds=[0, 3]",
                      "baselines.ablations=[sen,erm]")  # RQ3's ablations too (the default run is Table II's)
    results = json.loads((tmp_path / "results.json").read_text())
    check_summary(results["methods"], T_METHODS)
    for name, s in results["methods"].items():  # trained methods: one entry pooling both seeds
        if name.startswith("RS-") and name != "RS-selected":
            assert "per_seed" not in s, name
            continue
        seeds = s["per_seed"]
        assert [p["seed"] for p in seeds] == [0, 3], name
        assert s["roc_auc_mean"] == pytest.approx(np.mean([p["roc_auc_mean"] for p in seeds]), abs=1e-12), name
        assert s["roc_auc_seed_min"] == min(p["roc_auc_mean"] for p in seeds), name
    assert (tmp_path / "checkpoints" / "intersad_t" / "seed3" / "checkpoint.pt").exists()
    assert (tmp_path / "checkpoints" / "intersad_t_paper_loop" / "seed3" / "checkpoint.pt").exists()
    # the paper loop trained both seeds as one population, whose own checkpoint went once theirs were written
    assert results["config"]["train"]["population"] is True
    assert not list((tmp_path / "checkpoints").glob("**/population_*/checkpoint.pt"))
    # metric names are path-safe (tracking.metric_path): "w/o" does not split a method's CSV folder (or its
    # wandb panel), and no folder has spaces or parentheses; each is its method's checkpoint folder's name
    scalars = next((tmp_path / "logs").glob("*/scalars"))
    assert (scalars / "intersad_t_w_o_sen" / "seed3" / "loss_reconstruction.csv").exists()
    assert (scalars / "ddpg" / "seed0" / "return.csv").exists() and not (scalars / "InterSAD-T w").exists()
    assert (scalars / "eval" / "intersad_t_w_o_erm" / "roc_auc_mean.csv").exists()
    assert all((d / "intersad_t_paper_loop" / "seed0").is_dir() for d in (scalars, tmp_path / "checkpoints"))
    assert not [p for p in scalars.rglob("*") if set(p.name) & set(" ()/[]")]
    for path in scalars.rglob("*.csv"):  # each a table with its header once, then (step, value) rows
        header, *rows = path.read_text().splitlines()
        assert header == "step,value" and rows and all(len(r.split(",")) == 2 and r[0].isdigit() for r in rows), path
    assert results["config"]["body"]["name"] == "cheetah"
    assert "| InterSAD-T |" in proc.stdout  # the markdown table is printed
    assert proc.stdout.strip() in (tmp_path / "intersad_t.log").read_text()  # and what was printed is in the run log
    assert (tmp_path / "roc.png").stat().st_size > 0
    assert (tmp_path / "checkpoints" / "intersad_t" / "seed0" / "checkpoint.pt").exists()
    # the checkpoint scores a new fleet without retraining
    score = run_command([sys.executable, str(ROOT / "recipes" / "score.py"),
                         str(tmp_path / "checkpoints" / "intersad_t" / "seed0" / "checkpoint.pt"), "--systems", "60"],
                        timeout=120, cwd=ROOT)
    assert score.returncode == 0, score.stderr[-2000:]
    assert "roc_auc=" in score.stdout


@pytest.mark.slow
def test_intersad_r_smoke(tmp_path):
    run_recipe("intersad_r.py", "preset=smoke", f"run_dir={tmp_path}")
    results = json.loads((tmp_path / "results.json").read_text())
    assert [r["fake_click_ratio"] for r in results["runs"]] == [0.005, 0.01, 0.015]
    for r in results["runs"]:
        check_summary(r["methods"], R_METHODS)
    assert (tmp_path / "roc_fake_click_ratio0.01.png").exists()
    logs = {p: p.read_text() for p in (tmp_path / "logs").rglob("*.csv") if "/time/" not in str(p)}
    assert any("/eval_fake_click_ratio0_01/" in str(p) for p in logs)
    assert (tmp_path / "summary.png").stat().st_size > 1000  # the three ratios in one figure
    run_recipe("intersad_r.py", "preset=smoke", f"run_dir={tmp_path}")  # a rerun of a finished run: every log once
    assert {p: p.read_text() for p in logs} == logs
    # the synthetic users' trained probe is tested, and re-scored from its checkpoint, with its blank pages
    # and at the gain the run chose (the same label-free choice, made again)
    state = load_checkpoint(tmp_path / "checkpoints" / "intersad_r" / "seed0" / "checkpoint.pt")
    tested = checkpoint_method(state)
    assert isinstance(tested.probe, BlankPages) and tested.probe.every == results["config"]["test"]["blank_every"] == 2
    chosen = {(g["method"], g["seed"]): g for g in results["gains"]}
    gains = results["config"]["test"]["gains"]
    assert all(len(g["steadiness"]) == len(gains) and g["gain"] in gains for g in chosen.values())
    assert getattr(tested.probe.policy, "gain", 1.0) == chosen["InterSAD-R", 0]["gain"]
    assert (tmp_path / "gains.png").stat().st_size > 1000  # each probe's steadiness against its gain
    for key, value, problem in (("blank_every", -1, "must be an int >= 0"),  # someone else's checkpoint: named
                                ("gains", [0.5, 0.0], "must be a list of at least 1 finite number(s) > 0 and <= 1")):
        bad = {**state, "config": {**state["config"], "test": {**state["config"]["test"], key: value}}}
        with pytest.raises(ConfigError, match=re.escape(f"the checkpoint's test.{key}={value!r}: {problem}")):
            checkpoint_method(bad)
    # a checkpoint older than test.gains: recipes/score.py sets it all the same (its rule checks it); a key
    # that no rule knows is still refused
    old = tmp_path / "old" / "checkpoint.pt"
    old.parent.mkdir()
    del state["config"]["test"]["gains"]
    atomic_save(state, old)
    for setting, expected in (("test.gains=[0.5,1.0]", "roc_auc="), ("test.gains=[0.5,2]", "> 0 and <= 1"),
                              ("test.gainz=[0.5]", "no key test.gainz in the checkpoint's config")):
        score = run_command([sys.executable, str(ROOT / "recipes" / "score.py"), str(old), "--systems", "300",
                             "--set", setting], timeout=120, cwd=ROOT)
        assert expected in score.stdout + score.stderr, (setting, score.stderr[-2000:])


@pytest.mark.slow
def test_an_intersad_r_seed_trains_as_it_would_alone(tmp_path):
    """Seed 1 of a two-seed run is seed 1 run alone: its models are built from its own seed, not from
    the stream another seed left (each seed's InterSAD-R and w/o SEN, the same test fleets)."""
    per_seed = {}
    for name, seeds in (("two", "[0,1]"), ("alone", "[1]")):
        run_recipe("intersad_r.py", "preset=smoke", f"run_dir={tmp_path / name}", f"train.seeds={seeds}",
                   "baselines.random=false", "baselines.rra=false", "anomaly.strengths=[0.01]")
        results = json.loads((tmp_path / name / "results.json").read_text())
        per_seed[name] = [{m: [p for p in r["methods"][m]["per_seed"] if p["seed"] == 1]
                           for m in ("InterSAD-R", "InterSAD-R w/o SEN")} for r in results["runs"]]
    assert per_seed["two"] == per_seed["alone"]


@pytest.mark.slow
def test_intersad_r_keeps_the_candidate_whose_reward_stands_out(tmp_path):
    """train.candidates=2: candidate 0 is the plain run's model, candidate 1 one of its own, and the
    one of higher signal-to-noise is evaluated; a rerun with one candidate loads, not retrains."""
    common = ("preset=smoke", "baselines.random=false", "baselines.rra=false", "baselines.ablations=[]",
              "anomaly.strengths=[0.01]", "test.repeats=1")
    run_recipe("intersad_r.py", *common, f"run_dir={tmp_path / 'two'}", "train.candidates=2")
    run_recipe("intersad_r.py", *common, f"run_dir={tmp_path / 'plain'}")

    def policy(run, member):
        return load_checkpoint(tmp_path / run / "checkpoints" / "intersad_r" / member / "checkpoint.pt")[
            "state_dicts"]["policy"]

    first, second, plain = policy("two", "seed0"), policy("two", "seed0_candidate1"), policy("plain", "seed0")
    assert all(torch.equal(first[k], plain[k]) for k in plain)
    assert not all(torch.equal(first[k], second[k]) for k in plain)
    [kept] = json.loads((tmp_path / "two" / "results.json").read_text())["candidates"]
    assert kept["method"] == "InterSAD-R" and kept["seed"] == 0 and len(kept["signal_to_noise"]) == 2
    assert kept["signal_to_noise"][kept["kept"]] == max(kept["signal_to_noise"])

    stamp = (tmp_path / "two" / "checkpoints" / "intersad_r" / "seed0_candidate1" / "checkpoint.pt").stat().st_mtime
    run_recipe("intersad_r.py", *common, f"run_dir={tmp_path / 'two'}", "train.candidates=1")
    assert "candidates" not in json.loads((tmp_path / "two" / "results.json").read_text())
    assert (tmp_path / "two" / "checkpoints" / "intersad_r" / "seed0" / "checkpoint.pt").stat().st_mtime < stamp


@pytest.mark.slow
def test_intersad_r_on_robots_adds_the_searched_probe(tmp_path):
    run_recipe("intersad_r.py", "env=cheetah_reward", "preset=smoke", f"run_dir={tmp_path}", "baselines.ablations=[]",
               "baselines.rra=false", "train.seeds=2", "train.select_every=5")
    results = json.loads((tmp_path / "results.json").read_text())
    assert [r["reward_scale"] for r in results["runs"]] == [1.1, 1.2, 1.5]
    for r in results["runs"]:
        check_summary(r["methods"], {"InterSAD-R", "InterSAD-R (search)", "RR-iForest", "RR-LOF", "RR-OCSVM"})
        assert [p["seed"] for p in r["methods"]["InterSAD-R (search)"]["per_seed"]] == [0, 1]
    for seed in (0, 1):  # each seed's search checkpointed, so a rerun resumes it
        assert (tmp_path / "checkpoints" / "intersad_r_search" / f"seed{seed}" / "search.pt").exists()
    state = load_checkpoint(tmp_path / "checkpoints" / "intersad_r" / "seed0" / "checkpoint.pt")
    assert state["extra"]["selection"]["select"]["iteration"] in (5, 10, 15, 20)  # chosen by the signal-to-noise


@pytest.mark.slow
def test_encoder_swap_is_one_override(tmp_path):
    run_recipe("intersad_t.py", "preset=smoke", f"run_dir={tmp_path}", "model.encoder=gru", "baselines.ddpg=false",
               "baselines.random=false", "baselines.ablations=[]", "test.repeats=1", "diagnosis.enabled=false")
    results = json.loads((tmp_path / "results.json").read_text())
    assert set(results["methods"]) == {"InterSAD-T", "InterSAD-T (paper loop)",
                                       "InterSAD-T (paper loop, proxy-selected)"}
    assert results["config"]["model"]["encoder"] == "gru"


@pytest.mark.parametrize("recipe", ["intersad_t", "intersad_r"])
def test_unknown_config_key_is_refused(recipe):
    with initialize_config_dir(str(ROOT / "recipes" / "config" / recipe), version_base=None):
        cfg = compose("config", overrides=["preset=smoke"])
        assert cfg.train.iterations == 20
        with pytest.raises(ConfigCompositionException, match="trian"):
            compose("config", overrides=["trian.iterations=3"])
        with pytest.raises(ConfigCompositionException, match="nope"):
            compose("config", overrides=["preset=nope"])


def _parts(seed=0):
    torch.manual_seed(seed)
    env = registry.make_fleet("cheetah", num_systems=12, anomaly_ratio=0.0, num_probe=4, obs_noise=0.02, seed=seed)
    obs_dim, act_dim = env.observation_spec[keys.OBS].shape[-1], env.action_spec.shape[-1]
    policy = make_policy(obs_dim, act_dim, hidden=(32, 32))
    enc = make_encoder(LSTMSeq, obs_dim, act_dim, hidden=8, embed_dim=4)
    dec = make_decoder(LSTMSeq, obs_dim, act_dim, hidden=8, embed_dim=4)
    return env, policy, ReconstructionLoss(enc, dec), SENLoss(policy, enc)


def _train(directory, iterations, checkpoint_every):
    env, policy, model_loss, sen = _parts()
    buffer = make_trajectory_buffer(1000, scratch_dir=directory / "replay" / "storage", batch_size=4)
    schedule = TrainSchedule(iterations=iterations, warmup=2, checkpoint_every=checkpoint_every)
    train(env=env, policy=policy, model_loss=model_loss, sen_loss=sen, buffer=buffer, schedule=schedule,
          checkpointer=Checkpointer(directory / "ckpt", body="cheetah"), progress=False)
    return policy, model_loss, buffer


def test_interrupted_training_resumes_where_it_stopped(tmp_path):
    straight, straight_model, _ = _train(tmp_path / "a", iterations=8, checkpoint_every=4)
    _train(tmp_path / "b", iterations=4, checkpoint_every=4)  # "interrupted" after 4 iterations
    resumed, resumed_model, buffer = _train(tmp_path / "b", iterations=8, checkpoint_every=4)
    assert len(buffer) == 8 * 4  # the replay came back with the checkpoint, then grew
    assert Checkpointer(tmp_path / "b" / "ckpt", body="cheetah").load()["iteration"] == 8
    for a, b in zip(list(straight.parameters()) + list(straight_model.parameters()),
                    list(resumed.parameters()) + list(resumed_model.parameters())):
        torch.testing.assert_close(a, b)


def test_checkpoint_of_another_body_is_refused(tmp_path):
    _train(tmp_path, iterations=2, checkpoint_every=0)
    with pytest.raises(BodyMismatchError, match="trained on body 'cheetah'.*uses body 'walker'"):
        Checkpointer(tmp_path / "ckpt", body="walker").load()


@pytest.mark.slow
def test_wandb_logs_offline_without_network(tmp_path):
    code = (
        "from intersad.tracking import make_logger\n"
        f"logger = make_logger('wandb', {str(tmp_path)!r}, 'test', config={{'a': 1}})\n"
        "logger.log_scalar('x', 1.0, step=1)\n"
        "logger.experiment.finish()\n"
    )
    env = {k: v for k, v in os.environ.items() if not k.startswith("WANDB")}
    for _ in range(2):  # the second process is a resume of the same run directory
        proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, env=env)
        assert proc.returncode == 0, proc.stderr[-2000:]
    runs = sorted((tmp_path / "wandb").glob("offline-run-*"))
    run_id = (tmp_path / "wandb_id").read_text()
    assert len(runs) == 2 and all(r.name.endswith(f"-{run_id}") for r in runs)  # one wandb run, continued


def test_unknown_logger_backend_is_named():
    from intersad.tracking import make_logger

    with pytest.raises(ValueError, match="logger.backend='tensorbored'"):
        make_logger("tensorbored", "/tmp", "x")


def test_csv_logs_have_a_header_that_a_resume_keeps(tmp_path):
    from intersad.tracking import make_logger, rewind

    logger = make_logger("csv", tmp_path, "x")
    for step in range(5):
        logger.log_scalar("m/seed0/loss", step / 10, step=step)
    path = next(tmp_path.rglob("loss.csv"))
    rewind(logger, "m", 2)
    assert path.read_text() == "step,value\n0,0.0\n1,0.1\n2,0.2\n"
    again = make_logger("csv", tmp_path, "x")  # a resumed run appends, no second header
    again.log_scalar("m/seed0/loss", 0.3, step=3)
    assert path.read_text().splitlines()[1:] == ["0,0.0", "1,0.1", "2,0.2", "3,0.3"]


@pytest.mark.slow
def test_readers_choose_the_searched_probes_detector_and_a_resume_may_change_them(tmp_path):
    common = ("preset=smoke", f"run_dir={tmp_path}", "baselines.ddpg=false", "baselines.paper_loop=false",
              "test.repeats=1", "diagnosis.enabled=false")
    checkpoint = tmp_path / "checkpoints" / "intersad_t" / "seed0" / "checkpoint.pt"
    proc = run_recipe("intersad_t.py", *common, "proxy.readers=[lof]")
    assert re.search(r"InterSAD-T seed 0: read by lof \(proxy ROC-AUC lof 0\.\d{3}\)", proc.stdout)
    assert "RS-selected seed 0: read by lof" in proc.stdout
    state = load_checkpoint(checkpoint)
    assert state["extra"]["detector"] == "lof"  # the reader's, not the search's iforest
    assert type(checkpoint_method(state).detector).__name__ == "LOF"  # and recipes/score.py reads with it
    run_recipe("intersad_t.py", *common, "proxy.readers=null")  # resumed without: the search's own choice again
    assert load_checkpoint(checkpoint)["extra"]["detector"] == "iforest"


@pytest.mark.slow
def test_test_defects_give_one_table_each(tmp_path):
    run_recipe("intersad_t.py", "preset=smoke", f"run_dir={tmp_path}", "baselines.ddpg=false",
               "baselines.paper_loop=false",
               "test.repeats=1", "test.defects=[thick_cheetah,weak_back_actuators_cheetah]")
    results = json.loads((tmp_path / "results.json").read_text())
    runs = results["runs"]
    assert [r["defect"] for r in runs] == ["thick_cheetah", "weak_back_actuators_cheetah"]
    # each defect's flagged systems diagnosed, and the diagnosis measured against the true defect
    rows = results["diagnosis"]["rows"]
    assert [(r["defect"], r["seed"]) for r in rows] == [("thick_cheetah", 0), ("weak_back_actuators_cheetah", 0)]
    assert rows[0]["truth"] == "radius +0.087 (8)" and rows[1]["truth"] == "gear -0.13 (3)"
    assert all(isinstance(r["top1"], bool) and 0 <= r["systems"] <= 1 and "seconds" not in r for r in rows)
    assert results["diagnosis"]["summary"]["defects"] == 2
    assert runs[0]["methods"]["RS-iForest"] != runs[1]["methods"]["RS-iForest"]  # other defects, other tables
    for r in runs:
        check_summary(r["methods"], {"InterSAD-T", "RS-selected", "RS-iForest", "RS-LOF", "RS-OCSVM", "RS-kNN"})


@pytest.mark.slow
def test_a_test_defect_the_body_lacks_is_refused_before_training(tmp_path):
    proc = run_command([sys.executable, str(ROOT / "recipes" / "intersad_t.py"), "preset=smoke",
                        f"run_dir={tmp_path}", "test.defects=[thick_cheetah,damped_knees_walker]"],
                       timeout=120, cwd=ROOT)
    assert proc.returncode != 0 and "no joint named" in proc.stderr, proc.stderr[-2000:]
    assert not (tmp_path / "checkpoints").exists()


def test_a_feature_the_searched_probe_cannot_give_is_refused_before_training(tmp_path):
    proc = run_command([sys.executable, str(ROOT / "recipes" / "intersad_t.py"), "preset=smoke",
                        f"run_dir={tmp_path}", "test.feature=embedding"],
                       timeout=120, cwd=ROOT)
    assert proc.returncode == 2 and "test.feature=embedding: must be one of" in proc.stderr, proc.stderr[-2000:]
    assert not (tmp_path / "checkpoints").exists()
