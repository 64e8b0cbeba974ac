"""Every bad input is refused up front: one line ``error: <the key or option as typed>: ...``, status 2,
before anything trains or is written.

The recipes run in this process (``runpy``, as ``python recipes/X.py ARGS`` runs them) to keep the
table fast; two cases run the real entry points in subprocesses to show they behave the same.
"""

import copy
import csv
import dataclasses
import os
import re
import runpy
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir
from hydra.core.global_hydra import GlobalHydra
from omegaconf import OmegaConf

from components import cli
from intersad.checkpoint import Checkpointer
from intersad.config import ConfigError, validate
from intersad.probe_search import SearchSchedule
from intersad.probes import OpenLoopSequence
from intersad.report import file_suffixes
from intersad.training import TrainSchedule
from tests.test_screening import ARM

ROOT = Path(__file__).resolve().parents[1]
ENV = {**{k: v for k, v in os.environ.items() if k != "HYDRA_FULL_ERROR"}, "PYTHONWARNINGS": "ignore"}

# (recipe, overrides after preset=smoke, how the one line starts after "error: ")
RECIPE_BAD = [
    # Hydra's own refusals, one line each, naming the override as typed
    ("intersad_t", ["foo=1"], "foo=1: no key foo in the config"),
    ("intersad_t", ["train.batchsize=16"],
     "train.batchsize=16: no key train.batchsize in the config (did you mean train.batch_size?)"),
    ("intersad_t", ["+train.batchsize=16"],
     "+train.batchsize=16: no key train.batchsize in the config (did you mean train.batch_size?)"),
    ("intersad_t", ["++trian.iterations=3"], "++trian.iterations=3: no key trian.iterations in the config (did you"),
    ("intersad_t", ["proxy.surrogates.lof=batch_iforest"],
     "proxy.surrogates.lof=batch_iforest: no key proxy.surrogates.lof in the config"),
    ("intersad_t", ["train=3"], "train=3: train is a section of the config"),
    ("intersad_t", ["preset=nosuch"], "preset=nosuch: unknown preset; shipped: [full, smoke]"),
    ("intersad_t", ["body=nosuch"],
     "body=nosuch: unknown body; shipped: [ant, cheetah, hopper, mjcf, quadruped, walker], or path/to/robot.xml"),
    ("intersad_t", ["body=/no/robot.xml"], "body=/no/robot.xml: no such MJCF file"),
    ("intersad_t", ["train.batch_size=[1,"], "train.batch_size=[1,: no viable alternative"),
    ("intersad_t", ["train.batch_size=16,32"], "train.batch_size=16,32: Ambiguous value"),
    ("intersad_t", ["~nosuch"], "~nosuch: Could not delete from config"),
    ("intersad_t", ["+seed=3"], "+seed=3: Could not append to config"),
    ("intersad_r", ["env=nosuch"], "env=nosuch: unknown env; shipped: [cheetah_reward, synthetic, virtualtaobao]"),
    ("intersad_r", ["trian.iterations=3"], "trian.iterations=3: no key trian.iterations in the config (did you mean"),
    # the schedules' own checks are the rules
    ("intersad_t", ["search.elites=30"], "search.elites=30: must be <= search.initial=4"),
    ("intersad_r", ["search.elites=30"], "search.elites=30: must be <= search.initial=4"),
    ("intersad_t", ["search.finalists=-1"], "search.finalists=-1: must be an int >= 0"),
    ("intersad_t", ["search.mutation_std=0"], "search.mutation_std=0: must be a finite number > 0"),
    ("intersad_t", ["proxy.parts=1.5"], "proxy.parts=1.5: must be a finite number >= 0 and <= 1"),
    ("intersad_t", ["proxy.part_tail=0"], "proxy.part_tail=0: must be a finite number > 0 and <= 1"),
    ("intersad_t", ["diagnosis.num_systems=0"], "diagnosis.num_systems=0: must be an int >= 1"),
    ("intersad_t", ["diagnosis.null_systems=10"], "diagnosis.null_systems=10: must be an int >= 20"),
    ("intersad_t", ["diagnosis.enabled=maybe"], "diagnosis.enabled=maybe: must be true or false"),
    ("intersad_t", ["proxy.part_systems=1"], "proxy.part_systems=1: must be an int >= 2"),
    ("intersad_t", ["train.log_every=-1"], "train.log_every=-1: must be an int >= 0"),
    ("intersad_t", ["train.warmup=1.5"], "train.warmup=1.5: must be an int >= 0"),
    ("intersad_t", ["train.checkpoint_every=true"], "train.checkpoint_every=true: must be an int"),
    ("intersad_r", ["train.lr_model=0"], "train.lr_model=0: must be a finite number > 0"),
    # sizes that would not fit in memory, refused before building
    ("intersad_t", ["test.num_systems=1000000000"], "test.num_systems=1000000000: the run would hold at least"),
    ("intersad_t", ["train.num_systems=100000000"], "train.num_systems=100000000: the run would hold at least"),
    ("intersad_t", ["train.num_systems=1e8"], "train.num_systems=100000000.0: must be an int >= 2"),
    ("intersad_t", ["replay.capacity=100000000000", "train.iterations=100000000"],
     "replay.capacity=100000000000: the run would hold at least"),
    ("intersad_r", ["test.num_systems=1000000000"], "test.num_systems=1000000000: the run would hold at least"),
    # test defects: distinct names, a list
    ("intersad_t", ["test.defects=[thick_cheetah,thick_cheetah]"],
     "test.defects=[thick_cheetah, thick_cheetah]: entries 0 and 1 are both thick_cheetah"),
    ("intersad_t", ["test.defects=[{name:a/b,edits:[{kind:geom,field:density,names:[torso],scale:2}]},"
                    "{name:a/b,edits:[{kind:geom,field:density,names:[torso],scale:3}]}]"],
     "test.defects=[{name: a/b"),
    ("intersad_t", ["test.defects=thick_cheetah"], "test.defects=thick_cheetah: must be a list of defects"),
    # a few of the rules, through the real main
    ("intersad_t", ["train.batch_size=0"], "train.batch_size=0: must be an int >= 2"),
    ("intersad_t", ["env.defect=thick_walker"], "env.defect=thick_walker: defect 'thick_walker' on cheetah"),
    ("intersad_t", ["+proxy.surrogates.lof=bogus"], "proxy.surrogates={iforest: batch_iforest, lof: bogus}: lof:"),
    ("intersad_r", ["sen.target=x"], "sen.target=x: must be one of"),
]


def _one_line(code, err: str) -> str:
    errors = [line for line in err.splitlines() if line.startswith("error: ")]
    assert code == 2, err[-3000:]
    assert len(errors) == 1 and "Traceback" not in err, err[-3000:]
    return errors[0][len("error: "):]


def _recipe_main(recipe: str, args: list[str], monkeypatch, capsys) -> tuple[int, str]:
    """``python recipes/<recipe>.py ARGS`` in this process: its status and stderr."""
    monkeypatch.delenv("HYDRA_FULL_ERROR", raising=False)
    monkeypatch.setattr(sys, "argv", [f"{recipe}.py", *args])
    # Hydra would point the logging module at this test's captured streams, which close after it
    monkeypatch.setattr("hydra.core.utils.configure_log", lambda *args, **kwargs: None)
    monkeypatch.setattr("hydra._internal.hydra.configure_log", lambda *args, **kwargs: None)
    GlobalHydra.instance().clear()
    capsys.readouterr()
    try:
        runpy.run_path(str(ROOT / "recipes" / f"{recipe}.py"), run_name="__main__")
        code = 0
    except SystemExit as e:
        code = e.code
    finally:
        GlobalHydra.instance().clear()
    return code, capsys.readouterr().err


@pytest.mark.parametrize("recipe,args,message", RECIPE_BAD, ids=[" ".join(b[1])[:60] for b in RECIPE_BAD])
def test_a_bad_recipe_input_is_one_line_status_2_before_anything_trains(recipe, args, message, tmp_path,
                                                                        monkeypatch, capsys):
    run_dir = tmp_path / "run"
    code, err = _recipe_main(recipe, ["preset=smoke", f"run_dir={run_dir}", *args], monkeypatch, capsys)
    line = _one_line(code, err)
    assert line.startswith(message), line
    assert not (run_dir / "checkpoints").exists()


def test_hydra_full_error_shows_the_traceback_instead(monkeypatch):
    monkeypatch.setenv("HYDRA_FULL_ERROR", "1")
    monkeypatch.setattr(sys, "argv", ["intersad_t.py", "preset=smoke", "train.batchsize=16"])
    GlobalHydra.instance().clear()
    with pytest.raises(ConfigError, match="train.batchsize=16: no key"):
        runpy.run_path(str(ROOT / "recipes" / "intersad_t.py"), run_name="__main__")


def test_hydra_flags_pass_through_unchecked(monkeypatch, capsys, tmp_path):
    code, _ = _recipe_main("intersad_t", ["--cfg", "job", "preset=smoke", f"run_dir={tmp_path}"], monkeypatch, capsys)
    assert code == 0 and not (tmp_path / "checkpoints").exists()


@pytest.mark.slow
def test_the_real_entry_points_behave_the_same(tmp_path, robot_checkpoint):
    recipe = subprocess.run([sys.executable, str(ROOT / "recipes" / "intersad_t.py"), "preset=smoke",
                             f"run_dir={tmp_path / 'run'}", "train.batchsize=16"],
                            capture_output=True, text=True, cwd=ROOT, env=ENV, timeout=300)
    assert _one_line(recipe.returncode, recipe.stderr).startswith("train.batchsize=16: no key train.batchsize")
    assert not (tmp_path / "run" / "checkpoints").exists()
    fleet = tmp_path / "fleet.yaml"
    fleet.write_text('systems:\n  - {name: a, repeat: 25, label: "no"}\n')
    screen = subprocess.run([str(Path(sys.executable).with_name("intersad")), "screen", str(robot_checkpoint),
                             str(fleet), "--out", str(tmp_path / "out")],
                            capture_output=True, text=True, cwd=ROOT, env=ENV, timeout=300)
    assert _one_line(screen.returncode, screen.stderr).startswith(f"{fleet}: systems[0].label=no: must be 0 or 1")
    assert not (tmp_path / "out").exists()


# ---------------------------------------------------------------------------------- score.py, screen
# a two-link robot whose parts the README's fleet.yaml names (its actuators "shoulder" and "elbow")
ROBOT = ARM.format(density=1000, extra="").replace('name="shoulder_motor"', 'name="shoulder"').replace(
    'name="elbow_motor"', 'name="elbow"')
WEAK_ELBOW = "[{kind: actuator, field: gear, names: [elbow], scale: 0.5}]"


@pytest.fixture(scope="module")
def robot_checkpoint(tmp_path_factory) -> Path:
    """A searched probe's checkpoint of a two-link robot (the README's robot.xml), as a run writes it."""
    directory = tmp_path_factory.mktemp("robot")
    (directory / "robot.xml").write_text(ROBOT)
    with initialize_config_dir(str(ROOT / "recipes" / "config" / "intersad_t"), version_base=None):
        cfg = compose("config", overrides=["preset=smoke", f"run_dir={directory / 'run'}", "body=mjcf",
                                           f"env.body={directory / 'robot.xml'}", "body.name=robot",
                                           f"env.defect={WEAK_ELBOW}"])
    checkpointer = Checkpointer(directory / "run" / "checkpoints" / "intersad_t" / "seed0", body="robot",
                                config=OmegaConf.to_container(cfg, resolve=True))
    checkpointer.save(iteration=1, modules={"policy": OpenLoopSequence(torch.zeros(10, 2))}, optimizers={}, done=True,
                      extra={"detector": "iforest"})
    return checkpointer.path


SCORE_BAD = [
    (["--detector", "nosuch"], "--detector=nosuch: unknown detector 'nosuch'"),
    (["--detector", "{name:iforest,trees:5}"], "--detector={name:iforest,trees:5}: got an unexpected keyword"),
    (["--detector", "{name:iforest"], "--detector={name:iforest: not a name or a mapping"),
    (["--feature", "nosuch"], "--feature=nosuch: must be one of"),
    (["--feature", "embedding"], "--feature=embedding: this checkpoint's probe has no encoder"),
    (["--set", "env.obs_noise=nan"], "--set env.obs_noise=nan: must be a finite number >= 0"),
    (["--set", "foo=1"], "--set foo=1: no key foo in the checkpoint's config"),
    (["--set", "policy.name=rnn"], "--set policy.name=rnn: unknown policy 'rnn'"),
    (["--systems", "1"], "--systems=1: must be >= 2"),
    (["--systems", "abc"], "argument --systems: invalid int value: 'abc'"),
    (["--systems", "1000000000"], "--systems=1000000000: the fleet would hold at least"),
    (["--anomaly-ratio", "1.5"], "--anomaly-ratio=1.5: must be in (0, 1)"),
]


@pytest.mark.parametrize("args,message", SCORE_BAD, ids=[" ".join(b[0]) for b in SCORE_BAD])
def test_a_bad_score_option_is_one_line_status_2(robot_checkpoint, args, message, monkeypatch, capsys):
    monkeypatch.delenv("HYDRA_FULL_ERROR", raising=False)
    score = runpy.run_path(str(ROOT / "recipes" / "score.py"))
    out = robot_checkpoint.parent / "scores"
    with pytest.raises(SystemExit) as exit:
        score["main"]([str(robot_checkpoint), *args])
    assert _one_line(exit.value.code, capsys.readouterr().err).startswith(message)
    assert not out.exists()


FLEET = "systems:\n  - {name: a, repeat: 20}\n  - {name: b, repeat: 5, label: 1, defect: " + WEAK_ELBOW + "}\n"
# (intersad screen's options, the fleet file's text (None: FLEET), how the line starts after "error: ")
SCREEN_BAD = [
    (["--detector", "nosuch"], None, "--detector=nosuch: unknown detector 'nosuch'"),
    (["--detector", "{name: lof, k: 3}"], None, "--detector={name: lof, k: 3}: got an unexpected keyword"),
    (["--top", "0"], None, "--top=0: must be an int >= 1"),
    (["--seed", "-1"], None, "--seed=-1: must be an int >= 0"),
    (["--top", "x"], None, "argument --top: invalid int value: 'x'"),
    ([], 'systems:\n  - {name: a, repeat: 25, label: "no"}\n', "{fleet}: systems[0].label=no: must be 0 or 1"),
    ([], "systems:\n  - {name: a, repeat: 25, label: 2}\n", "{fleet}: systems[0].label=2: must be 0 or 1"),
    ([], "systems:\n  - {name: a, repeat: 5}\n  - {name: b, repeat: 0}\n",
     "{fleet}: systems[1].repeat=0: must be an int >= 1"),
    ([], "systems:\n  - {name: a, repeat: 5}\n  - {name: b, repeat: -1}\n",
     "{fleet}: systems[1].repeat=-1: must be an int >= 1"),
    ([], "systems:\n  - {name: a, repeat: 5}\n  - {name: b, repeat: five}\n",
     "{fleet}: systems[1].repeat=five: must be an int >= 1"),
    ([], "systems:\n  - {name: a, repeat: 1000000000000}\n", "{fleet}: systems[0].repeat=1000000000000: "),
    ([], "systems: []\n", "{fleet}: a YAML fleet is a mapping with a non-empty list 'systems'"),
    ([], "systems:\n  - {name: a, repeat: 5\n", "{fleet}: not valid YAML at line 3"),
    ([], "systems:\n  - {name: a, repeat: 2}\n  - {name: a_1}\n",
     "{fleet}: systems[1].name=a_1: system 'a_1' is named by systems[0] too"),
    ([], "systems:\n  - {name: a, repeats: 2}\n", "{fleet}: systems[0].repeats: unknown key"),
    ([], "systems:\n  - {name: a, repeat: 2, defect: [{kind: actuator, field: gear, names: [knee], scale: 2}]}\n",
     "{fleet}: systems[0].defect: "),
    ([], "bodies: robot.xml\nsystems:\n  - {name: a, repeat: 2}\n", "{fleet}: bodies: unknown key"),
    ([], "systems:\n  - {name: a}\n", "{fleet}: 1 system; a fleet to screen needs >= 2"),
]


def _screen(robot_checkpoint, args, capsys, monkeypatch):
    monkeypatch.delenv("HYDRA_FULL_ERROR", raising=False)
    with pytest.raises(SystemExit) as exit:
        cli.main(["screen", str(robot_checkpoint), *args])
    return _one_line(exit.value.code, capsys.readouterr().err)


@pytest.mark.parametrize("args,text,message", SCREEN_BAD, ids=[" ".join(b[0]) or b[1][:40] for b in SCREEN_BAD])
def test_a_bad_screen_option_or_fleet_is_one_line_status_2(robot_checkpoint, tmp_path, args, text, message, capsys,
                                                            monkeypatch):
    fleet = tmp_path / "fleet.yaml"
    fleet.write_text(FLEET if text is None else text)
    line = _screen(robot_checkpoint, [str(fleet), "--out", str(tmp_path / "out"), *args], capsys, monkeypatch)
    assert line.startswith(message.replace("{fleet}", str(fleet))), line
    assert not (tmp_path / "out").exists()


def test_screen_refuses_an_out_that_is_a_file_and_bad_labels_csv(robot_checkpoint, tmp_path, capsys, monkeypatch):
    fleet = tmp_path / "fleet.yaml"
    fleet.write_text(FLEET)
    (tmp_path / "file").write_text("")
    line = _screen(robot_checkpoint, [str(fleet), "--out", str(tmp_path / "file")], capsys, monkeypatch)
    assert line.startswith(f"--out={tmp_path / 'file'}: a file, not a directory")
    robots = tmp_path / "robots"
    robots.mkdir()
    for i in range(3):
        (robots / f"r{i}.xml").write_text(ROBOT)
    for rows, message in ((["r0,1", "r1,2", "r2,0"], "labels.csv: line 3 (r1) label=2: must be 0 or 1"),
                          (["r0,yes", "r1,0", "r2,0"], "labels.csv: line 2 (r0) label=yes: must be 0 or 1"),
                          (["r0,1", "r1,0"], "labels.csv: no row for systems ['r2']"),
                          (["r0,1", "r9,0", "r2,0"], "labels.csv: line 3 (r9) label: no system 'r9'")):
        (robots / "labels.csv").write_text("system,label\n" + "\n".join(rows) + "\n")
        line = _screen(robot_checkpoint, [str(robots), "--out", str(tmp_path / "out")], capsys, monkeypatch)
        assert line.startswith(f"{robots}: {message}"), line
    assert not (tmp_path / "out").exists()


def _readme_fleet() -> str:
    """The fleet.yaml the README prints, as printed."""
    readme = (ROOT / "README.md").read_text()
    block = re.search(r"where `fleet\.yaml` is\n\n((?: {4}.*\n)+)", readme)
    assert block, "README.md: no fleet.yaml example after 'where `fleet.yaml` is'"
    return "".join(line[4:] + "\n" for line in block[1].splitlines())


def test_the_readmes_fleet_yaml_screens_as_printed(robot_checkpoint, tmp_path, capsys, monkeypatch):
    text = _readme_fleet()
    assert "body: robot.xml" in text and "label: 1" in text
    (tmp_path / "robot.xml").write_text(ROBOT)
    fleet = tmp_path / "fleet.yaml"
    fleet.write_text(text)
    _, names, labels = cli.load_fleet(fleet, {"body": "cheetah", "horizon": 10})
    assert names[:2] == ["line_a_0", "line_a_1"] and names[-1] == "suspect_4" and len(names) == 100
    assert labels == [None] * 95 + [True] * 5  # labelled and unlabelled systems mix
    cli.main(["screen", str(robot_checkpoint), str(fleet), "--out", str(tmp_path / "out")])
    out = capsys.readouterr().out
    assert "metrics over the 5 labelled systems of 100: one class only among them" in out, out
    rows = list(csv.DictReader(open(tmp_path / "out" / "scores.csv")))
    assert {r["label"] for r in rows if r["system"].startswith("line_a")} == {""}


def test_partly_labelled_fleets_score_their_labelled_systems_and_names_cannot_run_as_formulas(
        robot_checkpoint, tmp_path, capsys):
    fleet = tmp_path / "fleet.yaml"
    fleet.write_text("systems:\n  - {name: '=HYPERLINK(1)', label: 0}\n  - {name: '+1', label: 0}\n"
                     "  - {name: '-1', label: 1, defect: " + WEAK_ELBOW + "}\n  - {name: '@x'}\n"
                     "  - {name: n, repeat: 20, label: 0}\n  - {name: u, repeat: 20}\n"
                     "  - {name: d, repeat: 4, label: true, defect: " + WEAK_ELBOW + "}\n")
    cli.main(["screen", str(robot_checkpoint), str(fleet), "--out", str(tmp_path / "out")])
    out = capsys.readouterr().out
    assert "roc_auc=" in out and "metrics over the 27 labelled systems of 48" in out, out
    rows = {r["system"]: r for r in csv.DictReader(open(tmp_path / "out" / "scores.csv"))}
    assert {"'=HYPERLINK(1)", "'+1", "'-1", "'@x", "n_0"} <= set(rows)
    assert rows["'@x"]["label"] == "" and rows["'-1"]["label"] == "1" and rows["n_0"]["label"] == "0"


# ------------------------------------------------------------------------------ one source of truth
def _compose(recipe, overrides):
    with initialize_config_dir(str(ROOT / "recipes" / "config" / recipe), version_base=None):
        return compose("config", overrides=["preset=smoke", "run_dir=/nonexistent", *overrides])


def _rules(recipe):
    return runpy.run_path(str(ROOT / "recipes" / f"{recipe}.py"))


SCHEDULES = {"search": SearchSchedule, "train": TrainSchedule}
# values of every kind a command line gives: the schedules refuse some of them for each of their fields
TRIED = (-1, 0, 1, 5, 0.5, 1.5, "x", True, None)


def _refusal(cls, section, field, value, cfg):
    """What ``cls`` says of ``section.field=value`` beside the config's other values, or None if it takes it."""
    values = OmegaConf.to_container(cfg[section], resolve=True)
    values = {f.name: values[f.name] for f in dataclasses.fields(cls) if f.name in values}
    try:
        cls(**{**values, field: value})
    except (ConfigError, TypeError) as e:
        return str(e)


@pytest.mark.parametrize("recipe", ["intersad_t", "intersad_r"])
def test_every_value_a_schedule_refuses_the_recipe_refuses_first_with_its_words(recipe):
    """The schedules' checks are the recipes' rules: ``validate`` (the first thing a recipe runs)
    refuses every value ``SearchSchedule`` or ``TrainSchedule`` would refuse, with the schedule's own
    message where no plainer rule spoke first; and a value both take passes."""
    module, base = _rules(recipe), _compose(recipe, [])
    refused = 0
    for section, cls in SCHEDULES.items():
        for field in (f.name for f in dataclasses.fields(cls) if f.name in base[section]):  # the recipe's keys
            for value in TRIED:
                cfg = copy.deepcopy(base)
                OmegaConf.update(cfg, f"{section}.{field}", value)
                said = _refusal(cls, section, field, value, cfg)
                if said is None:
                    continue
                refused += 1
                with pytest.raises(ConfigError) as error:
                    validate(cfg, module["RULES"], module["CHECKS"])
                if f"{section}.{field}" in module["RULES"]:  # a plain rule of the key's own spoke first
                    assert str(error.value).startswith(f"{section}.{field}="), (str(error.value), said)
                else:  # the schedule's own words ("search.elites=2: must be <= search.initial=1")
                    assert str(error.value) == said
    assert refused > 50  # the test tried what matters
    validate(base, module["RULES"], module["CHECKS"])


def test_what_train_schedule_allows_the_recipes_allow():
    module = _rules("intersad_t")
    validate(_compose("intersad_t", ["train.log_every=0"]), module["RULES"], module["CHECKS"])


def test_the_shipped_full_presets_fit_in_memory_for_every_body():
    module = _rules("intersad_t")
    for body in sorted(p.stem for p in (ROOT / "recipes" / "config" / "intersad_t" / "body").glob("*.yaml")):
        if body != "mjcf":  # a preset of a file of the user's (env.body=...)
            validate(_compose("intersad_t", ["preset=full", f"body={body}"]), module["RULES"], module["CHECKS"])
    module = _rules("intersad_r")
    for env in ("synthetic", "cheetah_reward"):
        validate(_compose("intersad_r", ["preset=full", f"env={env}"]), module["RULES"], module["CHECKS"])


def test_output_file_names_come_from_a_defects_name_never_its_repr():
    edits = [{"kind": "geom", "field": "density", "names": ["torso"], "scale": 2.0}]
    assert file_suffixes([{}, {"defect": "thick_cheetah", "obs_noise": 0.02}, {"fake_click_ratio": 0.005}]) == [
        "", "_defectthick_cheetah_obs_noise0.02", "_fake_click_ratio0.005"]  # as before for shipped names
    named, other, unnamed = file_suffixes([{"defect": {"name": "a/b c", "edits": edits}},
                                           {"defect": {"name": "a b/c", "edits": edits}}, {"defect": edits}])
    assert re.fullmatch(r"_defecta_b_c_[0-9a-f]{8}", named) and re.fullmatch(r"_defecta_b_c_[0-9a-f]{8}", other)
    assert named != other and unnamed == "_defectedits"  # a collision gets a stable hash; no "/" or braces
    assert file_suffixes([{"defect": {"name": "a/b c", "edits": edits}}, {"defect": "a b/c"}])[0] == named
