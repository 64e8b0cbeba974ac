"""The library face: ``import intersad`` stays light, its names resolve lazily, its examples run
(doctests), ``intersad --version``, and the example scripts of ``examples/`` at small sizes."""

import csv
import doctest
import re
import sys
from pathlib import Path

import pytest

import intersad
from tests.scripts import run_command

ROOT = Path(__file__).resolve().parents[1]
INTERSAD = Path(sys.executable).with_name("intersad")  # the console script pyproject.toml declares
METRICS = re.compile(r"roc_auc=(\d\.\d{3}) ap=(\d\.\d{3}) precision_at_n=(\d\.\d{3})")


def run(*args, timeout=300):
    return run_command([str(a) for a in args], timeout=timeout, cwd=ROOT)


def test_import_intersad_imports_neither_torch_nor_mujoco():
    code = ("import sys, intersad; heavy = [m for m in ('torch', 'mujoco', 'dm_control', 'components') "
            "if m in sys.modules]; assert not heavy, heavy; print(sorted(intersad.__all__))")
    proc = run(sys.executable, "-c", code)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "make_fleet" in proc.stdout


def test_every_name_of_the_face_resolves():
    for name in intersad.__all__:
        assert getattr(intersad, name) is not None, name
        assert name in dir(intersad)
    assert intersad.make_fleet.__module__ == "components.registry"
    assert intersad.search_probe.__module__ == "intersad.probe_search"
    with pytest.raises(AttributeError, match="no attribute 'nosuch'"):
        intersad.nosuch


def test_the_face_doctests_pass():
    results = doctest.testmod(intersad, optionflags=doctest.ELLIPSIS, report=True)
    assert results.attempted >= 30 and results.failed == 0, results


@pytest.mark.slow
def test_version_is_the_installed_distribution_s():
    from importlib.metadata import version

    assert intersad.__version__ == version("intersad")
    proc = run(INTERSAD, "--version")
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert proc.stdout.strip() == f"intersad {intersad.__version__}"


def _metrics(stdout: str) -> list[tuple[float, float, float]]:
    return [tuple(map(float, m)) for m in METRICS.findall(stdout)]


@pytest.mark.slow
def test_example_screen_my_robot_runs_small(tmp_path):
    proc = run(sys.executable, ROOT / "examples" / "screen_my_robot.py", "--small", "--out", tmp_path)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "40 robots screened (4 defective)" in proc.stdout, proc.stdout
    (metrics,) = _metrics(proc.stdout)
    assert all(0 <= x <= 1 for x in metrics)
    with open(tmp_path / "scores.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 40 and {"system", "score", "rank", "label"} <= set(rows[0])
    assert sorted(int(r["rank"]) for r in rows)[0] == 1
    assert (tmp_path / "ranking.png").stat().st_size > 0 and (tmp_path / "arm.xml").is_file()


@pytest.mark.slow
def test_example_users_synthetic_runs_small():
    proc = run(sys.executable, ROOT / "examples" / "users_synthetic.py", "--small")
    assert proc.returncode == 0, proc.stderr[-3000:]
    for name in ("searched probe", "RS-selected", "random probe"):
        assert f"{name}: roc_auc=" in proc.stdout, proc.stdout
    metrics = _metrics(proc.stdout)
    assert len(metrics) == 3 and all(0 <= x <= 1 for m in metrics for x in m)
