"""The benchmark scripts at tiny sizes: they run and their last line carries the keys docs/performance.md names.

They run as subprocesses, on the package as it is on disk, so they are kept apart from the modules'
own tests (a mutation run, tests/mutation.py, would run them without effect for every mutant).
"""

import json
import sys
from pathlib import Path

import pytest

from tests.scripts import run_command

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_the_fleet_benchmark_prints_its_json_last():
    """benchmarks/fleet_step.py at a tiny size: the last line carries every key docs/performance.md names."""
    out = run_command([sys.executable, "benchmarks/fleet_step.py", "--systems", "8", "--steps", "12",
                          "--reference-steps", "3", "--rounds", "2"],
                      cwd=ROOT, check=True)
    result = json.loads(out.stdout.strip().splitlines()[-1])
    for key in ("fast_steps_per_s", "reference_steps_per_s", "raw_mujoco_steps_per_s", "build_1000_s"):
        assert result[key] > 0, key
    assert result["body"] == "cheetah" and result["systems"] == 8
    assert len(result["rounds"]["fast"]) == 2


@pytest.mark.slow
def test_the_training_speed_benchmark_prints_its_json_last():
    """benchmarks/train_step.py at a tiny size: the keys docs/performance.md names, a floor under the loop, bad sizes
    refused."""
    run = [sys.executable, "benchmarks/train_step.py", "--k", "1", "2", "--rounds", "1", "--warmup-iterations", "20",
           "--sen-iterations", "20", "--skip", "10", "--floor-iterations", "5"]
    out = run_command(run, cwd=ROOT, check=True)
    result = json.loads(out.stdout.strip().splitlines()[-1])
    assert result["body"] == "cheetah" and set(result["k"]) == {"1", "2"} and result["extrapolated"]
    for k, r in result["k"].items():
        assert r["iterations_per_s"] == pytest.approx(int(k) * 4500 / r["full_training_s"])
        assert 0 < r["floor_training_s"] < r["full_training_s"]
        assert set(r["floor_ms"]) == {"collect", "model", "sen", "sen_forward"}
    bad = run_command([*run[:-6], "--skip", "5"], cwd=ROOT)
    assert bad.returncode == 2 and "--skip=5 must be a multiple of train.log_every=10" in bad.stderr


@pytest.mark.slow
def test_the_search_benchmark_prints_its_json_last():
    """benchmarks/search_step.py at a tiny size: both candidate times, their ratio, the rank
    correlations and a search's wall time; fewer than 3 sequences refused."""
    small = ["proxy.num_normal=40", "proxy.per_group=8", "proxy.draws=1", "proxy.validation=1", "search.initial=3",
             "search.generations=1", "search.population=2", "search.elites=1", "search.finalists=1", "workers=1"]
    out = run_command([sys.executable, "benchmarks/search_step.py", "--sequences", "3", *small],
                      cwd=ROOT, check=True)
    result = json.loads(out.stdout.strip().splitlines()[-1])
    assert result["body"] == "cheetah" and result["sequences"] == 3 and result["workers"] == 1
    assert set(result["candidate_s"]) == {"sklearn", "fast"} and min(result["candidate_s"].values()) > 0
    assert result["speedup"] == pytest.approx(result["candidate_s"]["sklearn"] / result["candidate_s"]["fast"],
                                              rel=0.01)
    assert -1 <= result["rank_correlation"] <= 1 and -1 <= result["rank_correlation_reseeded"] <= 1
    assert result["regret"] >= 0 and result["search_s"] > 0
    bad = run_command([sys.executable, "benchmarks/search_step.py", "--sequences", "2"], cwd=ROOT)
    assert bad.returncode == 2 and "--sequences 2" in bad.stderr


@pytest.mark.slow
def test_the_diagnosis_benchmark_prints_its_json_last():
    """benchmarks/diagnosis.py at a tiny size: a row per shipped defect of the body, the summary's shares."""
    out = run_command([sys.executable, "benchmarks/diagnosis.py", "--body", "hopper", "--systems", "40", "--small"],
                      cwd=ROOT, check=True)
    result = json.loads(out.stdout.strip().splitlines()[-1])
    assert [r["defect"] for r in result["rows"]][:2] == ["thick_hopper", "weak_hip_knee_hopper"]
    assert len(result["rows"]) == 8 and {r["set"] for r in result["rows"]} == {"thick", "unseen", "single_part"}
    summary = result["summary"]
    for key in ("group_top1", "group_top3", "change_within_30", "systems_top3"):
        assert 0 <= summary[key] <= 1, key
    assert summary["group_top1"] <= summary["group_top3"] and summary["defects"] == 8
    assert summary["build_seconds_max"] > 0 and summary["screen_and_diagnose_seconds_max"] > 0
    bad = run_command([sys.executable, "benchmarks/diagnosis.py", "--body", "hopper", "--systems", "10"],
                      cwd=ROOT)
    assert bad.returncode == 2 and "--systems=10: needs >= 20" in bad.stderr


@pytest.mark.slow
def test_the_users_ceiling_benchmark_prints_its_json_last():
    """benchmarks/users_ceiling.py at a small size: a row per oracle probe; the blank-page probe catches
    the click-inflaters alone, a mid-band one both kinds; too small a fleet refused."""
    out = run_command([sys.executable, "benchmarks/users_ceiling.py", "--systems", "2000", "--fleets", "1",
                       "--ratios", "0.015"], cwd=ROOT, check=True)
    rows = {r["probe"]: r for r in json.loads(out.stdout.strip().splitlines()[-1])["rows"]}
    assert set(rows) == {"no clicks", "band 1", "band 2", "half and half"}
    assert all(0 <= r[k] <= 1 for r in rows.values() for k in ("roc_auc", "ap", "precision_at_n"))
    assert rows["band 1"]["roc_auc"] > 0.95 > rows["no clicks"]["roc_auc"]  # a deflater shows only on a clicked page
    bad = run_command([sys.executable, "benchmarks/users_ceiling.py", "--systems", "100"], cwd=ROOT)
    assert bad.returncode == 2 and "--systems=100: needs >= 200" in bad.stderr
