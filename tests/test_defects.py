"""Defects: each edit changes what it claims, defects compose, mass handling is explicit, bad defects fail loudly."""

import mujoco
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from components import registry
from components.bodies import ANT, CHEETAH, HOPPER, QUADRUPED, WALKER
from components.defects import THICK_ANT, THICK_CHEETAH, THICK_HOPPER, THICK_QUADRUPED, THICK_WALKER
from intersad.defect_edits import (
    Defect,
    DefectError,
    actuator_gear,
    as_defect,
    defect_from_config,
    geom_density,
    geom_friction,
    geom_length,
    geom_mass,
    geom_radius,
    joint_damping,
    joint_stiffness,
)
from intersad.fleet import FleetEnv
from tests.scripts import run_command

CHEETAH_CAPSULES = ["torso", "head", "bthigh", "bshin", "bfoot", "fthigh", "fshin", "ffoot"]


def _geom(model, name):
    return mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, name)


def _body(model, name):
    return mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, name)


def _capsule_volume(radius, half_length):
    return np.pi * radius**2 * (4 / 3 * radius + 2 * half_length)


def test_thick_cheetah_density_consistent():
    normal, thick = CHEETAH.compile(), CHEETAH.compile(THICK_CHEETAH)
    for g in CHEETAH_CAPSULES:
        assert normal.geom_size[_geom(normal, g), 0] == pytest.approx(0.046)
        assert thick.geom_size[_geom(thick, g), 0] == pytest.approx(0.050)
    for limb in ["bthigh", "bshin", "bfoot", "fthigh", "fshin", "ffoot"]:  # one capsule per limb body
        b, half = _body(normal, limb), normal.geom_size[_geom(normal, limb), 1]
        ratio = _capsule_volume(0.050, half) / _capsule_volume(0.046, half)
        assert thick.body_mass[b] / normal.body_mass[b] == pytest.approx(ratio, rel=1e-9)
        assert (thick.body_inertia[b] >= ratio * normal.body_inertia[b] * (1 - 1e-9)).all()
    assert normal.body_mass.sum() == pytest.approx(21.18, abs=0.01)
    assert thick.body_mass.sum() == pytest.approx(25.36, abs=0.01)


def test_thick_cheetah_settotalmass_kept():
    normal = CHEETAH.compile(mass="settotalmass")
    thick = CHEETAH.compile(THICK_CHEETAH, mass="settotalmass")
    assert normal.body_mass.sum() == pytest.approx(14.0) and thick.body_mass.sum() == pytest.approx(14.0)
    torso = _body(normal, "torso")
    assert normal.body_mass[torso] == pytest.approx(6.25, abs=0.01)
    assert thick.body_mass[torso] == pytest.approx(6.21, abs=0.01)
    assert thick.body_mass[_body(thick, "bthigh")] > normal.body_mass[_body(normal, "bthigh")]


def test_defect_mass_option_overrides_fleet():
    fleet = FleetEnv(CHEETAH, [None, Defect(THICK_CHEETAH, name="thick_14", mass="settotalmass")], mass="density")
    assert fleet.models[0].body_mass.sum() == pytest.approx(21.18, abs=0.01)
    assert fleet.models[1].body_mass.sum() == pytest.approx(14.0)


@pytest.mark.parametrize("body, defect, expected", [
    (WALKER, THICK_WALKER, {"torso": 0.075, "right_thigh": 0.055, "left_leg": 0.045, "right_foot": 0.055}),
    (QUADRUPED, THICK_QUADRUPED, {"thigh_front_left": 0.088, "shin_back_right": 0.0715, "foot_back_left": 0.0605}),
    (HOPPER, THICK_HOPPER, {"torso": 0.0653 * 1.1, "calf": 0.033, "foot": 0.044}),
])
def test_shipped_thick_defects(body, defect, expected):
    normal, thick = body.compile(), body.compile(defect)
    for geom, radius in expected.items():
        assert thick.geom_size[_geom(thick, geom), 0] == pytest.approx(radius)
    assert thick.body_mass.sum() > normal.body_mass.sum()
    untouched = [i for i in range(normal.ngeom) if mujoco.mj_id2name(normal, mujoco.mjtObj.mjOBJ_GEOM, i) not in
                 {n for e in defect.edits for n in e.names}]
    np.testing.assert_array_equal(thick.geom_size[untouched], normal.geom_size[untouched])


def test_thick_ant_is_exactly_the_12_leg_capsules():
    normal, thick = ANT.compile(), ANT.compile(THICK_ANT)
    names = [mujoco.mj_id2name(normal, mujoco.mjtObj.mjOBJ_GEOM, i) for i in range(normal.ngeom)]
    legs = [i for i, n in enumerate(names) if n.endswith(("_aux_geom", "_leg_geom", "_ankle_geom"))]
    assert len(legs) == 12 and (normal.geom_type[legs] == mujoco.mjtGeom.mjGEOM_CAPSULE).all()
    np.testing.assert_allclose(normal.geom_size[legs, 0], 0.08)
    np.testing.assert_allclose(thick.geom_size[legs, 0], 0.088)
    np.testing.assert_array_equal(thick.geom_size[legs, 1], normal.geom_size[legs, 1])  # lengths kept
    others = [i for i in range(normal.ngeom) if i not in legs]
    np.testing.assert_array_equal(thick.geom_size[others], normal.geom_size[others])
    torso = _body(normal, "torso")
    assert thick.body_mass[torso] == normal.body_mass[torso] and thick.body_mass.sum() > normal.body_mass.sum()


def test_each_edit_changes_its_parameter():
    m0 = CHEETAH.compile()
    m = CHEETAH.compile(Defect(
        geom_length("bthigh", scale=2.0),  # size-defined capsule
        geom_length("torso", value=0.6),  # fromto capsule, stretched about its midpoint
        geom_friction("bfoot", value=0.9),
        joint_damping("bshin", add=1.0),
        joint_stiffness("fthigh", scale=0.5),
        actuator_gear("ffoot", value=45),
        geom_density("head", scale=2.0),
        geom_mass("fshin", value=3.0),
    ))
    assert m.geom_size[_geom(m, "bthigh"), 1] == pytest.approx(2 * m0.geom_size[_geom(m0, "bthigh"), 1])
    assert m.geom_size[_geom(m, "torso"), 1] == pytest.approx(0.6)
    np.testing.assert_allclose(m.geom_pos[_geom(m, "torso")], m0.geom_pos[_geom(m0, "torso")])
    assert m.geom_friction[_geom(m, "bfoot"), 0] == 0.9
    dof = m.jnt_dofadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, "bshin")]
    assert m.dof_damping[dof] == pytest.approx(m0.dof_damping[dof] + 1.0)
    j = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, "fthigh")
    assert m.jnt_stiffness[j] == pytest.approx(m0.jnt_stiffness[j] / 2)
    assert m.actuator_gear[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, "ffoot"), 0] == 45
    assert m.body_mass[_body(m, "fshin")] == pytest.approx(3.0)
    assert m.body_mass[_body(m, "torso")] > m0.body_mass[_body(m0, "torso")]  # the head geom got denser


def test_defects_compose_and_user_edits():
    def lighter_feet(spec):  # a user-written edit
        spec.geom("bfoot").density = 500.0  # MuJoCo's default is 1000

    a, b = geom_radius("bshin", value=0.06), lighter_feet
    composed = Defect(a, b, name="ab")
    assert (Defect(a, name="a") + b).edits == composed.edits == (a, b)
    assert Defect([a, b]).edits == (a, b)
    m = CHEETAH.compile(composed)
    assert m.geom_size[_geom(m, "bshin"), 0] == pytest.approx(0.06)
    m0 = CHEETAH.compile()
    assert m.body_mass[_body(m, "bfoot")] == pytest.approx(m0.body_mass[_body(m0, "bfoot")] / 2)
    assert composed == Defect(a, b, name="ab") and hash(composed) == hash(Defect(a, b, name="ab"))


@pytest.mark.parametrize("edit, field", [
    (geom_radius(["torso", "tail"], value=0.05), "tail"),
    (joint_damping("elbow", value=1.0), "elbow"),
    (actuator_gear("jetpack", value=1.0), "jetpack"),
])
def test_unknown_name_names_defect_systems_and_field(edit, field):
    message = rf"defect 'broken' on cheetah systems \[1\].*no \w+ named '{field}' \(field 'names'\)"
    with pytest.raises(DefectError, match=message):
        FleetEnv(CHEETAH, [None, Defect(edit, name="broken")])


def test_size_signature_change_is_refused():
    def add_tail(spec):
        spec.body("torso").add_geom(name="tail", type=mujoco.mjtGeom.mjGEOM_CAPSULE, size=[0.03, 0.1, 0])

    with pytest.raises(DefectError, match=r"defect 'tail'.*size signature.*ngeom 9 -> 10"):
        registry.make_fleet("cheetah", num_systems=4, anomaly_ratio=0.5, defect=Defect(add_tail, name="tail"))


def test_bad_edits_are_refused():
    with pytest.raises(DefectError, match="exactly one of value, add, scale"):
        geom_radius("torso", value=0.05, scale=1.1)
    with pytest.raises(DefectError, match="finite"):
        geom_radius("torso", scale=float("nan"))
    with pytest.raises(DefectError, match="ELLIPSOID"):
        QUADRUPED.compile(Defect(geom_radius("torso", scale=1.1)))
    with pytest.raises(DefectError, match="not callable"):
        Defect(0.05)
    with pytest.raises(DefectError, match="no explicit mass"):
        CHEETAH.compile(Defect(geom_mass("torso", scale=2.0)))


def test_tolerance_spreads_every_system_reproducibly():
    kwargs = dict(num_systems=20, anomaly_ratio=0.25, tolerance=0.01, seed=4)
    fleet, again = registry.make_fleet("cheetah", **kwargs), registry.make_fleet("cheetah", **kwargs)
    g = _geom(fleet.models[0], "bthigh")
    radii = np.array([m.geom_size[g, 0] for m in fleet.models])
    labels = fleet.labels.numpy()
    assert len({id(m) for m in fleet.models}) == 20  # every system its own model
    assert np.all(np.abs(radii[~labels] / 0.046 - 1) <= 0.01) and np.all(np.abs(radii[labels] / 0.050 - 1) <= 0.01)
    assert np.unique(radii).size == 20
    np.testing.assert_array_equal(radii, [m.geom_size[g, 0] for m in again.models])
    # spread of the default defect's parameters
    normal_fleet = registry.make_fleet("cheetah", num_systems=5, anomaly_ratio=0.0, tolerance=0.01)
    assert np.unique([m.geom_size[g, 0] for m in normal_fleet.models]).size == 5


# ---------------------------------------------------------------------------- defects written in a config
CONFIG_YAML = """
defect:
  - {kind: actuator, field: gear, names: [bthigh, fthigh], scale: 0.8}
  - {kind: joint, field: damping, names: [bshin], add: 1}
named:
  name: worn
  mass: settotalmass
  edits:
    - {kind: geom, field: density, names: torso, value: 1500}
"""


def test_config_list_is_the_python_defect():
    from omegaconf import OmegaConf

    cfg = OmegaConf.create(CONFIG_YAML)
    python = Defect(actuator_gear(["bthigh", "fthigh"], scale=0.8), joint_damping(["bshin"], add=1.0))
    parsed = defect_from_config(cfg.defect)
    assert parsed == python and hash(parsed) == hash(python)
    assert parsed.edits[0].names == ("bthigh", "fthigh")  # tuples: hashable for the compile cache
    assert as_defect(cfg.defect) == python
    named = defect_from_config(cfg.named)
    assert named == Defect(geom_density("torso", value=1500.0), name="worn", mass="settotalmass")
    fleet = registry.make_fleet("cheetah", num_systems=10, anomaly_ratio=0.2, defect=cfg.defect)
    assert {d for d in fleet.systems if d is not None} == {python}
    again = registry.make_fleet("cheetah", num_systems=10, anomaly_ratio=0.2, defect=python)
    defective = fleet.labels.numpy().argmax()
    assert fleet.models[defective] is again.models[defective]  # one compiled model, cached by the defect's hash


def test_hydra_override_reaches_make_fleet():
    from hydra import compose, initialize

    with initialize(config_path="../recipes/config/intersad_t", version_base=None):
        cfg = compose("config", overrides=["env.defect=[{kind:actuator,field:gear,names:[bthigh,fthigh],scale:0.8}]"])
    fleet = registry.make_fleet(cfg.env, num_systems=10, anomaly_ratio=0.2)
    assert {d for d in fleet.systems if d is not None} == {Defect(actuator_gear(["bthigh", "fthigh"], scale=0.8))}


_GOOD = {"kind": "joint", "field": "damping", "names": ["bshin"], "add": 1.0}


@pytest.mark.parametrize("entry, field, message", [
    ({**_GOOD, "scal": 2.0}, "scal", "unknown key"),
    ({k: v for k, v in _GOOD.items() if k != "kind"}, "kind", "missing"),
    ({k: v for k, v in _GOOD.items() if k != "field"}, "field", "missing"),
    ({k: v for k, v in _GOOD.items() if k != "names"}, "names", "missing"),
    ({**_GOOD, "names": []}, "names", "non-empty list"),
    ({**_GOOD, "names": ""}, "names", "non-empty list"),
    ({**_GOOD, "names": ["bshin", ""]}, "names", "non-empty list"),
    ({**_GOOD, "names": ["bshin", 3]}, "names", "non-empty list"),
    ({**_GOOD, "scale": 2.0}, "add/scale", "exactly one of value, add, scale"),
    ({k: v for k, v in _GOOD.items() if k != "add"}, "value/add/scale", "exactly one of value, add, scale"),
    ({**_GOOD, "add": "1.0"}, "add", "finite number"),
    ({**_GOOD, "add": True}, "add", "finite number"),
    ({**_GOOD, "add": float("inf")}, "add", "finite number"),
    ({**_GOOD, "field": "gear"}, "kind'/'field", "unknown edit joint_gear"),
])
def test_bad_config_entry_names_entry_and_field(entry, field, message):
    with pytest.raises(DefectError, match=rf"defect entry 1, field '{field}'.*{message}"):
        defect_from_config([_GOOD, entry])
    with pytest.raises(DefectError, match=rf"defect 'x' entry 1, field '{field}'"):
        defect_from_config({"name": "x", "edits": [_GOOD, entry]})


def test_bad_config_mapping_is_refused():
    with pytest.raises(DefectError, match=r"field 'kind': unknown key.*put it in a list"):
        defect_from_config(_GOOD)
    for edits in (None, [], (), _GOOD, "edits"):  # missing, empty, not a list
        with pytest.raises(DefectError, match=r"defect 'x', field 'edits'"):
            defect_from_config({"name": "x", "edits": edits} if edits is not None else {"name": "x"})
    for name in ("", 3, None):
        with pytest.raises(DefectError, match=r"defect, field 'name'"):
            defect_from_config({"name": name, "edits": [_GOOD]})
    with pytest.raises(DefectError, match=r"field 'mass'"):
        defect_from_config({"name": "x", "mass": "heavy", "edits": [_GOOD]})
    with pytest.raises(DefectError, match=r"defect entry 0: 0.5 is neither"):
        defect_from_config([0.5])


def test_unknown_element_is_refused_by_a_normal_fleet():
    """A training fleet carries no defect, yet a defect the body cannot take fails there, before training."""
    bad = [_GOOD, {"kind": "joint", "field": "damping", "names": ["bknee"], "add": 1.0}]
    message = r"defect 'defect' on cheetah: entry 1: .*no joint named 'bknee' \(field 'names'\)"
    with pytest.raises(DefectError, match=message):
        registry.make_fleet("cheetah", num_systems=4, anomaly_ratio=0.0, defect=bad)


# ---------------------------------------------------------------------------- the unseen-defect set
def test_unseen_defects_are_not_radius_changes_and_fit_their_body():
    from components.registry import BODIES, DEFECTS, UNSEEN_DEFECTS

    assert len(UNSEEN_DEFECTS) >= 6
    assert {"cheetah", "walker", "hopper"} <= {body for body, _ in UNSEEN_DEFECTS.values()}
    for name, (body, defect) in UNSEEN_DEFECTS.items():
        assert defect.name == name and DEFECTS[name] is defect
        assert all(e.field != "radius" for e in defect.edits)
        normal, model = BODIES[body].compile(), BODIES[body].compile(defect)
        changed = [f for f in ("actuator_gear", "dof_damping", "jnt_stiffness", "body_mass", "geom_friction")
                   if not np.array_equal(getattr(normal, f), getattr(model, f))]
        assert changed, f"{name} changes nothing on {body}"
        fleet = registry.make_fleet(body, num_systems=10, anomaly_ratio=0.2, defect=name)  # env.defect=<name>
        assert {d for d in fleet.systems if d is not None} == {defect}


def test_single_part_defects_edit_one_part_of_their_body():
    """Four or more per body, each one edit of one element (or of the geoms of one ant leg)."""
    from components.registry import BODIES, DEFECTS, SINGLE_PART_DEFECTS

    per_body = {}
    for name, (body, defect) in SINGLE_PART_DEFECTS.items():
        per_body[body] = per_body.get(body, 0) + 1
        assert defect.name == name and DEFECTS[name] is defect
        [edit] = defect.edits
        assert len(edit.names) == 1 or len({n.rsplit("_", 2)[0] for n in edit.names}) == 1, name  # one limb
        normal, model = BODIES[body].compile(), BODIES[body].compile(defect)
        changed = [f for f in ("actuator_gear", "dof_damping", "jnt_stiffness", "body_mass", "geom_size")
                   if not np.array_equal(getattr(normal, f), getattr(model, f))]
        assert changed, f"{name} changes nothing on {body}"
        fleet = registry.make_fleet(body, num_systems=10, anomaly_ratio=0.2, defect=name)
        assert {d for d in fleet.systems if d is not None} == {defect}
    assert {body: n >= 4 for body, n in per_body.items()} == dict.fromkeys(("cheetah", "walker", "hopper", "ant"), True)


def test_unseen_defect_on_the_wrong_body_names_it():
    message = r"defect 'weak_right_leg_walker' on cheetah: entry 0: .*no actuator named 'right_hip'"
    with pytest.raises(DefectError, match=message):
        registry.make_fleet("cheetah", num_systems=10, anomaly_ratio=0.1, defect="weak_right_leg_walker")


@pytest.mark.slow
def test_calibration_script_prints_its_json_last():
    """benchmarks/calibrate_defects.py at a tiny size, on a shipped defect and on a candidate."""
    import json
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    candidate = json.dumps([{"kind": "actuator", "field": "gear", "names": ["bthigh"], "scale": 0.5}])
    for args, feature in ((["--defects", "heavy_torso_cheetah"], "response"),
                          (["--body", "cheetah", "--defect", candidate, "--feature", "state"], "state")):
        out = run_command([sys.executable, "benchmarks/calibrate_defects.py", *args, "--sequences", "2",
                           "--systems", "40"], cwd=root, check=True)
        result = json.loads(out.stdout.strip().splitlines()[-1])
        (row,) = result["defects"].values()
        assert result["sequences"] == 2 and len(row["roc_auc"]) == 2 and row["body"] == "cheetah"
        assert result["feature"] == feature  # the recipe's default, or the one asked for
        assert row["worst"] <= row["median"] <= row["best"] <= 1


def test_unseen_benchmark_reads_finished_runs(tmp_path, capsys):
    """benchmarks/unseen_defects.py on run directories that already hold results.json: no recipe runs."""
    import importlib.util
    import json
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "benchmarks" / "unseen_defects.py"
    spec = importlib.util.spec_from_file_location("unseen_defects", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    for body, name, auc in (("cheetah", "heavy_torso_cheetah", 0.9), ("walker", "damped_knees_walker", 0.6)):
        (tmp_path / body).mkdir()
        methods = {"InterSAD-T": auc, "RS-selected": 0.72, "RS-iForest": 0.7, "RS-LOF": 0.75, "RS-OCSVM": 0.65}
        run = {"defect": name, "methods": {k: {"roc_auc_mean": v} for k, v in methods.items()}}
        (tmp_path / body / "results.json").write_text(json.dumps({"runs": [run]}))
    out = module.main(["--root", str(tmp_path), "--defects", "heavy_torso_cheetah", "damped_knees_walker"])
    assert out["heavy_torso_cheetah"]["intersad_t"] == 0.9 and out["damped_knees_walker"]["body"] == "walker"
    assert out["damped_knees_walker"]["best_rs"] == 0.75 and out["damped_knees_walker"]["best_rs_row"] == "RS-LOF"
    printed = capsys.readouterr().out.strip().splitlines()
    assert "| heavy_torso_cheetah | cheetah | 0.900 | 0.720 | 0.750 (RS-LOF) | 0.700 | 0.750 | 0.650 |" in printed
    assert "| **mean** | | 0.750 | 0.720 | 0.750 | 0.700 | 0.750 | 0.650 |" in printed
    assert json.loads(printed[-1])["defects"].keys() == out.keys()
    assert module.command("walker", ["damped_knees_walker", "heavy_torso_walker"], tmp_path, ["preset=smoke"])[2:] == [
        "body=walker", "test.defects=[damped_knees_walker,heavy_torso_walker]", "baselines.ddpg=false",
        "baselines.paper_loop=false", f"run_dir={tmp_path}", "preset=smoke"]


# ---------------------------------------------------------------------------- an edit changes exactly what it names
def _arrays(model) -> dict[str, np.ndarray]:
    """Every array field of a compiled model."""
    out = {}
    for name in dir(model):
        if not name.startswith("_"):
            value = getattr(model, name)
            if isinstance(value, np.ndarray):
                out[name] = value
    return out


def _changed_rows(before: dict, after: dict) -> dict[str, set[int]]:
    """``{field: rows that differ}`` over every array field (rows: the first axis, one per element)."""
    assert before.keys() == after.keys()
    changed = {}
    for name, a in before.items():
        b = after[name]
        assert a.shape == b.shape, name
        differs = ~((a == b) | (np.isnan(a) & np.isnan(b)) if a.dtype.kind == "f" else a == b)
        if differs.any():
            changed[name] = set(np.flatnonzero(differs.reshape(a.shape[0], -1).any(1)).tolist()) if a.ndim else {0}
    return changed


_OBJ = {"actuator": mujoco.mjtObj.mjOBJ_ACTUATOR, "joint": mujoco.mjtObj.mjOBJ_JOINT, "geom": mujoco.mjtObj.mjOBJ_GEOM}
_ONE_DOF = (int(mujoco.mjtJoint.mjJNT_HINGE), int(mujoco.mjtJoint.mjJNT_SLIDE))
_ROUND = tuple(int(t) for t in (mujoco.mjtGeom.mjGEOM_SPHERE, mujoco.mjtGeom.mjGEOM_CAPSULE,
                                 mujoco.mjtGeom.mjGEOM_CYLINDER))
_NUMBERS = {"value": st.floats(0.0, 300.0), "add": st.floats(0.1, 30.0), "scale": st.floats(0.2, 5.0)}


def _names(model, kind):
    ids = range({"actuator": model.nu, "joint": model.njnt, "geom": model.ngeom}[kind])
    if kind == "joint":  # the edits' fields are per-dof scalars: hinge and slide joints
        ids = [j for j in ids if model.jnt_type[j] in _ONE_DOF]
    return [mujoco.mj_id2name(model, _OBJ[kind], i) for i in ids]


@settings(max_examples=60)
@given(data=st.data(), body=st.sampled_from(["ant", "cheetah", "hopper", "quadruped", "walker"]),
       edit=st.sampled_from([(actuator_gear, "actuator", "actuator_gear"), (joint_damping, "joint", "dof_damping"),
                             (joint_stiffness, "joint", "jnt_stiffness")]),
       op=st.sampled_from(sorted(_NUMBERS)))
def test_an_edit_changes_exactly_its_named_elements_parameter(data, body, edit, op):
    """Actuator gear, joint damping and stiffness: the named elements' parameter takes the edited value;
    nothing else in the compiled model changes but those elements' own compiled quantities."""
    from components.registry import BODIES

    make, kind, field = edit
    model0 = BODIES[body].compile()
    names = data.draw(st.lists(st.sampled_from(_names(model0, kind)), min_size=1, unique=True), label="names")
    number = data.draw(_NUMBERS[op], label=op)
    model = BODIES[body].compile(Defect(make(names, **{op: number})))
    ids = [mujoco.mj_name2id(model0, _OBJ[kind], n) for n in names]
    # each field's own rows for the named elements: joints own their jnt_* and dof_* rows
    if kind == "actuator":
        rows = {"actuator": set(ids)}
    else:
        rows = {"jnt": set(ids), "dof": set(model0.jnt_dofadr[ids].tolist())}
    before, after = _arrays(model0), _arrays(model)
    old, new = (m[field].reshape(m[field].shape[0], -1)[:, 0] for m in (before, after))
    at = sorted(rows["actuator" if kind == "actuator" else field.split("_")[0]])
    expected = {"value": lambda x: np.full_like(x, number), "add": lambda x: x + number,
                "scale": lambda x: x * number}[op]
    np.testing.assert_allclose(new[at], expected(old[at]), rtol=1e-12, atol=0)
    for name, changed in _changed_rows(before, after).items():
        owner = name.split("_")[0]
        assert owner in rows and changed <= rows[owner], (name, sorted(changed), names)


@settings(max_examples=30)
@given(data=st.data(), body=st.sampled_from(["cheetah", "hopper", "walker"]),
       edit=st.sampled_from([(geom_radius, "scale", st.floats(0.5, 2.0)), (geom_density, "scale", st.floats(0.5, 2.0)),
                             (geom_friction, "value", st.floats(0.1, 2.0))]))
def test_a_geom_edit_changes_only_its_named_geoms_and_their_bodies_mass(data, body, edit):
    """A geom's edit moves mass and inertia through the whole tree, but only the named geoms' own
    rows change, and only the bodies that hold them change mass."""
    from components.registry import BODIES

    make, op, numbers = edit
    model0 = BODIES[body].compile()
    round_geoms = [n for n in _names(model0, "geom") if model0.geom_type[_geom(model0, n)] in _ROUND]
    names = data.draw(st.lists(st.sampled_from(round_geoms), min_size=1, unique=True), label="names")
    model = BODIES[body].compile(Defect(make(names, **{op: data.draw(numbers, label=op)})))
    ids = {_geom(model0, n) for n in names}
    changed = _changed_rows(_arrays(model0), _arrays(model))
    for name, where in changed.items():
        if name.startswith("geom_"):
            assert where <= ids, (name, sorted(where), names)
    assert changed.get("body_mass", set()) <= set(model0.geom_bodyid[sorted(ids)].tolist())


# ---------------------------------------------------------------------------- edits on a tiny hand-written spec
_TINY = """
<mujoco><worldbody><body name="b"><joint name="j" type="hinge" damping="0.5"/>
  <geom name="seg" type="capsule" fromto="0.1 0.2 0.3 0.5 -0.2 0.1" size="0.05" friction="0.7 0.02 0.001"/>
  <geom name="rod" type="capsule" size="0.04 0.3" pos="0 0 1"/>
</body></worldbody><actuator><motor name="m" joint="j" gear="30"/></actuator></mujoco>
"""
_SEG_A, _SEG_B = np.array([0.1, 0.2, 0.3]), np.array([0.5, -0.2, 0.1])  # |b - a| = 0.6: half-length 0.3


def _tiny_spec():
    return mujoco.MjSpec.from_string(_TINY)


@pytest.mark.parametrize("op, number, expected", [("scale", 1.5, 0.45), ("add", 0.1, 0.4), ("value", 0.2, 0.2)])
def test_fromto_capsule_length_edit_keeps_its_midpoint_and_axis(op, number, expected):
    """A fromto capsule's half-length is |b - a| / 2; a length edit stretches the segment about its midpoint."""
    spec = _tiny_spec()
    Defect(geom_length("seg", **{op: number})).apply(spec)
    a, b = np.asarray(spec.geom("seg").fromto[:3]), np.asarray(spec.geom("seg").fromto[3:])
    assert np.linalg.norm(b - a) / 2 == pytest.approx(expected)
    np.testing.assert_allclose((a + b) / 2, (_SEG_A + _SEG_B) / 2, atol=1e-12)
    np.testing.assert_allclose((b - a) / np.linalg.norm(b - a), (_SEG_B - _SEG_A) / 0.6, atol=1e-12)
    model = spec.compile()
    assert model.geom_size[_geom(model, "seg"), 1] == pytest.approx(expected)
    np.testing.assert_allclose(model.geom_pos[_geom(model, "seg")], (_SEG_A + _SEG_B) / 2, atol=1e-12)


def test_size_capsule_length_edit_and_friction_edit_change_their_scalar():
    spec = _tiny_spec()
    Defect(geom_length("rod", add=0.1), geom_friction("seg", scale=2.0)).apply(spec)
    assert spec.geom("rod").size[1] == pytest.approx(0.4)
    np.testing.assert_allclose(spec.geom("seg").friction, [1.4, 0.02, 0.001])  # the sliding coefficient only


@pytest.mark.parametrize("names", [[], (), [1], ["seg", 2]])
def test_spec_edit_names_must_be_a_non_empty_sequence_of_strings(names):
    with pytest.raises(DefectError, match="names"):
        geom_radius(names, value=0.05)


def test_reprs_show_the_operation_and_the_mass_given():
    assert repr(geom_radius("seg", value=0.05)) == "geom_radius(['seg'], value=0.05)"
    assert repr(joint_damping(["j", "k"], add=1.0)) == "joint_damping(['j', 'k'], add=1.0)"
    assert repr(actuator_gear("m", scale=0.5)) == "actuator_gear(['m'], scale=0.5)"
    edit = geom_radius("seg", value=0.05)
    assert repr(Defect(edit, name="x")) == "Defect(geom_radius(['seg'], value=0.05), name='x')"
    assert repr(Defect(edit, name="x", mass="density")) == (
        "Defect(geom_radius(['seg'], value=0.05), name='x', mass='density')")


def test_defect_equality_and_composition_keep_the_first_mass():
    a, b = geom_radius("seg", value=0.05), joint_damping("j", add=1.0)
    assert Defect(a, name="x") == Defect(a, name="x")
    for other in (Defect(b, name="x"), Defect(a, name="y"), Defect(a, name="x", mass="density"),
                  Defect(a, b, name="x")):
        assert Defect(a, name="x") != other
    assert Defect(a) != a and Defect(a) != "defect"
    dense, kept = Defect(a, name="a", mass="density"), Defect(b, name="b", mass="settotalmass")
    plain = Defect(b, name="b")
    assert (dense + plain).mass == "density" and (plain + dense).mass == "density"
    assert (dense + kept).mass == "density" and (kept + dense).mass == "settotalmass"
    assert (Defect(a, name="a") + plain).mass is None
    assert (dense + plain) == Defect(a, b, name="a+b", mass="density")


class _FixedDraw:
    """A stand-in ``np.random.Generator`` whose ``uniform`` returns a chosen draw and records its bounds."""

    def __init__(self, draw):
        self.draw, self.bounds = draw, []

    def uniform(self, low, high):
        self.bounds.append((low, high))
        return self.draw


@pytest.mark.parametrize("draw", [-0.3, 0.2])
def test_perturb_multiplies_by_one_plus_the_draw(draw):
    spec = _tiny_spec()
    rng = _FixedDraw(draw)
    Defect(geom_radius("seg", value=0.05), joint_damping("j", add=1.0)).perturb(spec, rng, 0.4)
    assert rng.bounds == [(-0.4, 0.4), (-0.4, 0.4)]
    assert spec.geom("seg").size[0] == pytest.approx(0.05 * (1 + draw))
    assert spec.joint("j").damping[0] == pytest.approx(0.5 * (1 + draw))


def test_perturb_spreads_within_tolerance_around_the_nominal():
    rng, tolerance = np.random.default_rng(0), 0.5
    ratios = []
    for _ in range(200):
        spec = _tiny_spec()
        Defect(geom_radius("seg", scale=1.0), actuator_gear("m", scale=1.0)).perturb(spec, rng, tolerance)
        ratios += [spec.geom("seg").size[0] / 0.05 - 1, spec.actuator("m").gear[0] / 30 - 1]
    ratios = np.array(ratios)
    assert np.all(np.abs(ratios) <= tolerance)
    assert ratios.min() < -0.4 and ratios.max() > 0.4 and abs(ratios.mean()) < 0.05  # uniform over the band


def test_config_interpolations_are_resolved():
    from omegaconf import OmegaConf

    cfg = OmegaConf.create({"factor": 0.8, "label": "worn", "defect": {"name": "${label}", "edits": [
        {"kind": "actuator", "field": "gear", "names": ["bthigh"], "scale": "${factor}"}]}})
    assert defect_from_config(cfg.defect) == Defect(actuator_gear("bthigh", scale=0.8), name="worn")


def test_config_lists_take_defects_and_edits_as_they_are():
    a, b = geom_radius("bshin", value=0.06), joint_damping("bshin", add=1.0)
    parsed = defect_from_config([_GOOD, Defect(a, name="inner"), b])
    assert parsed == Defect(joint_damping(["bshin"], add=1.0), a, b)
    assert defect_from_config({"name": "x", "edits": [Defect(a), b]}) == Defect(a, b, name="x")
