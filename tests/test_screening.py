"""Your own robot, your own defect: a body from an MJCF file, a YAML defect, a recipe run, ``intersad screen``."""

import ast
import csv
import sys
from pathlib import Path

import numpy as np
import pytest

from components import registry
from components.cli import load_fleet
from intersad.config import body_files
from intersad.screening import ranks
from tests.scripts import run_command

ROOT = Path(__file__).resolve().parents[1]
INTERSAD = Path(sys.executable).with_name("intersad")  # the console script pyproject.toml declares

ARM = """<mujoco model="arm">
  <option timestep="0.01"/>
  <worldbody>
    <body name="upper">
      <joint name="shoulder" type="hinge" axis="0 1 0" damping="0.1"/>
      <geom name="upper_geom" type="capsule" fromto="0 0 0 0 0 -0.3" size="0.04"/>
      <body name="lower" pos="0 0 -0.3">
        <joint name="elbow" type="hinge" axis="0 1 0" damping="0.1"/>
        <geom name="lower_geom" type="capsule" fromto="0 0 0 0 0 -0.3" size="0.03" density="{density}"/>
        {extra}
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor name="shoulder_motor" joint="shoulder" gear="5" ctrlrange="-1 1"/>
    <motor name="elbow_motor" joint="elbow" gear="5" ctrlrange="-1 1"/>
  </actuator>
  <sensor><jointpos name="elbow_angle" joint="elbow"/></sensor>
</mujoco>
"""
HEAVY_FOREARM = "[{kind: geom, field: density, names: [lower_geom], scale: 3.0}]"


def write_arm(path: Path, density: float = 1000.0, extra: str = "") -> Path:
    path.write_text(ARM.format(density=density, extra=extra))
    return path


def run(*args, timeout=600):
    proc = run_command([str(a) for a in args], timeout=timeout, cwd=ROOT)
    return proc


def scores_csv(path: Path) -> list[dict]:
    with open(path) as f:
        return list(csv.DictReader(f))


def test_the_framework_never_imports_the_components():
    """intersad/ is the framework: it takes built objects; names resolve in components/registry.py."""
    offenders = []
    for path in sorted((ROOT / "intersad").glob("*.py")):
        tree = ast.parse(path.read_text())
        # the one exception, the library face (intersad.make_fleet, load_method...): it imports components/
        # lazily, inside functions run on attribute access, never at `import intersad` (tests/test_library.py);
        # so only its module-level statements are read. Every other module keeps the rule throughout.
        nodes = tree.body if path.name == "__init__.py" else ast.walk(tree)
        for node in nodes:
            names = ([a.name for a in node.names] if isinstance(node, ast.Import) else
                     [node.module or ""] if isinstance(node, ast.ImportFrom) else [])
            offenders += [f"{path.name}:{node.lineno} {n}" for n in names if n.split(".")[0] == "components"]
    assert not offenders, offenders


@pytest.mark.slow
def test_a_user_body_and_defect_train_and_screen_from_files_only(tmp_path):
    body = write_arm(tmp_path / "arm.xml")
    trained = run(sys.executable, ROOT / "recipes" / "intersad_t.py", f"body={body}", "preset=smoke",
                  f"run_dir={tmp_path / 'run'}", f"env.defect={HEAVY_FOREARM}", "baselines.ddpg=false",
                  "baselines.ablations=[]", "diagnosis.enabled=false", "test.repeats=1")
    assert trained.returncode == 0, trained.stderr[-3000:]
    checkpoint = tmp_path / "run" / "checkpoints" / "intersad_t" / "seed0" / "checkpoint.pt"
    assert checkpoint.is_file()

    # a new fleet of the same robot, 10% of it with the heavy forearm, described in YAML
    fleet = tmp_path / "fleet.yaml"
    fleet.write_text(f"body: arm.xml\nsystems:\n  - {{name: ok, repeat: 54, label: 0}}\n"
                     f"  - {{name: heavy, repeat: 6, label: 1, defect: {HEAVY_FOREARM}}}\n")
    screened = run(INTERSAD, "screen", checkpoint, fleet, "--out", tmp_path / "screen", "--top", "6", "--diagnose")
    assert screened.returncode == 0, screened.stderr[-3000:]
    with open(tmp_path / "screen" / "diagnosis.csv") as f:  # what is wrong with them: the forearm's mass
        group = next(csv.DictReader(f))
    assert group["system"].startswith("flagged group") and group["cause"] in {"density of lower_geom",
                                                                               "radius of lower_geom"}, group
    assert "diagnosis of the" in screened.stdout and (tmp_path / "screen" / "diagnosis.png").is_file()
    rows = scores_csv(tmp_path / "screen" / "scores.csv")
    assert list(rows[0]) == ["system", "score", "rank", "flagged", "unstable", "label"] and len(rows) == 60
    assert {r["system"] for r in rows[:6]} == {f"heavy_{i}" for i in range(6)}  # the top ranks hold the defective
    assert (tmp_path / "screen" / "ranking.png").stat().st_size > 0
    auc = float(screened.stdout.split("roc_auc=")[1].split()[0])
    assert auc > 0.9, screened.stdout

    # the same robot as one MJCF file per system, no labels: a ranking only
    robots = tmp_path / "robots"
    robots.mkdir()
    for i in range(12):
        write_arm(robots / f"robot{i:02d}.xml", density=3000.0 if i in (3, 8) else 1000.0)
    screened = run(INTERSAD, "screen", checkpoint, robots, "--out", tmp_path / "screen_dir")
    assert screened.returncode == 0, screened.stderr[-3000:]
    rows = scores_csv(tmp_path / "screen_dir" / "scores.csv")
    assert list(rows[0]) == ["system", "score", "rank", "flagged", "unstable"] and "roc_auc" not in screened.stdout
    assert {r["system"] for r in rows[:2]} == {"robot03", "robot08"}

    # a robot with an extra part cannot be probed in the same batch: refused in one line, with the reason
    write_arm(robots / "robot99.xml", extra='<geom name="tool" type="sphere" size="0.02"/>')
    refused = run(INTERSAD, "screen", checkpoint, robots, "--out", tmp_path / "no")
    errors = [line for line in refused.stderr.splitlines() if line.startswith("error: ")]
    assert refused.returncode == 2 and len(errors) == 1, refused.stderr[-2000:]
    assert "robot99" in refused.stderr and "ngeom 2 -> 3" in refused.stderr and "Traceback" not in refused.stderr


def test_an_mjcf_body_reads_joint_states_and_named_sensors(tmp_path):
    path = write_arm(tmp_path / "arm.xml")
    plain = registry.body(str(path))
    sensed = registry.body({"path": str(path), "sensors": ["elbow_angle"], "reward_sensor": "elbow_angle"})
    assert (plain.name, plain.obs_dim, plain.action_dim) == ("arm", 4, 2) and sensed.obs_dim == 5
    heavy = [{"kind": "geom", "field": "density", "names": ["lower_geom"], "scale": 3.0}]
    fleet = registry.make_fleet({"body": {"path": str(path), "sensors": ["elbow_angle"]}, "defect": heavy},
                                num_systems=4, anomaly_ratio=0.25, seed=0)
    td = fleet.reset()
    qpos = fleet.physics_state()[:, fleet.layout.qpos]
    np.testing.assert_allclose(td["observation"][:, 4].numpy(), qpos[:, 1], atol=1e-6)  # the sensor: the elbow
    with pytest.raises(ValueError, match="no sensor named \\['wrist'\\]"):
        registry.body({"path": str(path), "sensors": ["wrist"]})
    with pytest.raises(FileNotFoundError, match="no such MJCF file"):
        registry.body(str(tmp_path / "missing.xml"))


def test_a_yaml_fleet_is_read_as_written_and_bad_entries_are_named(tmp_path):
    write_arm(tmp_path / "arm.xml")
    env = {"body": str(tmp_path / "arm.xml"), "horizon": 3}
    good = tmp_path / "fleet.yaml"
    good.write_text("systems:\n  - {name: a}\n  - {name: b, repeat: 2, defect: " + HEAVY_FOREARM + "}\n")
    fleet, names, labels = load_fleet(good, env)
    assert names == ["a", "b_0", "b_1"] and labels is None and fleet.horizon == 3
    assert [d is None for d in fleet.systems] == [True, False, False]
    bad = tmp_path / "bad.yaml"
    bad.write_text("systems:\n  - {name: a, strength: 2}\n")
    with pytest.raises(ValueError, match="systems\\[0\\].strength: unknown key"):
        load_fleet(bad, env)
    mixed = tmp_path / "mixed.yaml"  # labelled and unlabelled systems: the metrics read the labelled ones
    mixed.write_text("systems:\n  - {name: a, label: 1}\n  - {name: b}\n")
    assert load_fleet(mixed, env)[2] == [True, None]


def test_tied_scores_share_a_rank():
    np.testing.assert_array_equal(ranks(np.array([3.0, 1.0, 3.0, 2.0])), [1, 4, 1, 3])
    np.testing.assert_array_equal(ranks(np.ones(3)), [1, 1, 1])


def test_a_body_file_on_the_command_line_becomes_the_mjcf_preset(monkeypatch, tmp_path):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "robots").mkdir()
    write_arm(tmp_path / "robots" / "arm.xml")  # a file that is not there is refused, naming it
    seen = {}
    monkeypatch.setattr(sys, "argv", ["recipe", "body=robots/arm.xml", "preset=smoke"])
    body_files(lambda: seen.update(argv=list(sys.argv)))()
    assert seen["argv"][1:] == ["body=mjcf", f"env.body={Path('robots/arm.xml').resolve()}", "body.name=arm",
                                "preset=smoke"]


def _arm_fleet(tmp_path, n=40):
    import torch

    from intersad.evaluation import Method
    from intersad.probes import OpenLoopSequence

    heavy = [{"kind": "geom", "field": "density", "names": ["lower_geom"], "scale": 3.0}]  # HEAVY_FOREARM
    fleet = registry.make_fleet({"body": str(write_arm(tmp_path / "arm.xml")), "defect": heavy, "horizon": 5},
                                num_systems=n, anomaly_ratio=0.1, seed=0)
    probe = OpenLoopSequence(torch.linspace(-1, 1, 10).reshape(5, 2))
    return fleet, Method("probe", probe, registry.build("detector", "iforest"), "response")


def test_flagged_systems_are_exactly_those_the_detector_scores_above_its_threshold(tmp_path):
    from intersad import evaluation, keys
    from intersad.screening import screen

    fleet, method = _arm_fleet(tmp_path)
    found = screen(fleet, method, tmp_path / "out", names=[f"arm{i:02d}" for i in range(40)],
                   labels=fleet.labels.tolist())
    rows = scores_csv(tmp_path / "out" / "scores.csv")
    assert list(rows[0]) == ["system", "score", "rank", "flagged", "unstable", "label"]
    threshold, scores = found["threshold"], found["scores"]
    assert threshold is not None and not found["unstable"].any()
    np.testing.assert_array_equal(found["flagged"], scores > threshold)  # the detector's own labels_, same fit
    assert found["flagged"].sum() == 4  # iforest's contamination=0.1 of 40
    above = {f"arm{i:02d}" for i in np.flatnonzero(scores > threshold)}
    assert {r["system"] for r in rows if r["flagged"] == "1"} == above
    assert all(r["flagged"] == "1" for r in rows[:4]) and all(r["flagged"] == "0" for r in rows[4:])  # the top ranks
    # the scores are the test protocol's (evaluation.score): flagging refits nothing, changes nothing
    fleet.set_seed(0)
    td = evaluation.probe(fleet, method.policy(0))
    order = td[keys.SYSTEM_INDEX][:, 0].numpy()  # probing slot -> system
    np.testing.assert_allclose(found["scores"][order], evaluation.score(td, method, 0)[1])


def test_an_unlabelled_fleet_gets_its_ranking_figure_and_flags(tmp_path):
    from intersad.screening import screen

    fleet, method = _arm_fleet(tmp_path, n=30)
    found = screen(fleet, method, tmp_path / "out", names=[f"=robot {i}" for i in range(30)])
    assert (tmp_path / "out" / "ranking.png").stat().st_size > 1000 and found["metrics"] is None
    rows = scores_csv(tmp_path / "out" / "scores.csv")
    assert list(rows[0]) == ["system", "score", "rank", "flagged", "unstable"]  # no label column
    assert rows[0]["system"].startswith("'=robot")  # still never a formula
    assert sum(r["flagged"] == "1" for r in rows) == found["flagged"].sum() == 3


def test_the_names_column_of_ranking_png_sits_above_the_points_right_of_it():
    from intersad.screening import label_heights

    scores = np.sort(np.random.default_rng(0).normal(size=200))[::-1]
    heights, top = label_heights(scores, 10, 36, scores.min(), scores.max())
    assert len(heights) == 10 and np.all(np.diff(heights) < 0) and heights.min() > scores[36] and top > heights.max()
    assert (top - heights.min()) >= 0.5 * (top - scores.min()) - 1e-9  # half the axis for the names
