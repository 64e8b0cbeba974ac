"""Diagnosis (intersad/diagnosis.py): naming which parameter of the nominal body a flagged system has changed."""

import csv

import numpy as np
import pytest
import torch

from components import registry
from intersad import keys
from intersad.defect_edits import Defect, actuator_gear, geom_radius, joint_damping, joint_stiffness
from intersad.diagnosis import CONFIDENT, Cause, Diagnosis, Finding, Truth, assess, candidate_causes, true_cause
from intersad.evaluation import Method, probe
from intersad.features import features
from intersad.probes import OpenLoopSequence
from tests.test_screening import write_arm

SMALL = dict(num_systems=4, num_normal=48, null_systems=300, horizon=5)  # seconds, not the defaults' tens


@pytest.fixture(scope="module")
def arm(tmp_path_factory):
    body = registry.body(str(write_arm(tmp_path_factory.mktemp("arm") / "arm.xml")))
    sequence = OpenLoopSequence(torch.linspace(-1, 1, 10).reshape(5, 2).flip(0) * torch.tensor([1.0, -1.0]))
    return body, sequence, Diagnosis(body, sequence, obs_noise=0.02, **SMALL)


def responses(body, sequence, defect, n=40, seed=0):
    fleet = registry.make_fleet({"body": body, "defect": defect, "horizon": 5, "obs_noise": 0.02},
                                num_systems=n, anomaly_ratio=0.2, seed=seed)
    td = probe(fleet, sequence)
    return features(td, kind="response"), td.get(keys.LABEL)[:, 0].numpy()


@pytest.mark.parametrize("motor", ["elbow_motor", "shoulder_motor"])
def test_a_two_link_arm_with_one_weak_motor_is_diagnosed_as_that_motors_gear(arm, motor):
    body, sequence, diagnosis = arm
    x, labels = responses(body, sequence, Defect(actuator_gear([motor], scale=0.7)))
    group = diagnosis.group(x[labels])
    top = group.causes[0]
    assert (top.kind, top.elements) == ("gear", (motor,)) and group.single_cause, group
    assert abs(top.change - (-0.3)) <= 0.3 * 0.3, top  # within 30% of the true change
    assert 0 < top.probability <= 1 and group.causes[1].probability <= top.probability
    each = diagnosis.systems(x[labels])
    assert np.mean([any(c.kind == "gear" and c.elements == (motor,) for c in f.causes) for f in each]) >= 0.75
    # a normal system is no defect: most normal ones have no single cause
    assert np.mean([not f.single_cause for f in diagnosis.systems(x[~labels])]) >= 0.8


def test_a_heavier_forearm_and_a_stiffer_elbow_are_told_apart_from_a_weak_motor(arm):
    body, sequence, diagnosis = arm
    heavy = registry.defect([{"kind": "geom", "field": "density", "names": ["lower_geom"], "scale": 3.0}])
    x, labels = responses(body, sequence, heavy, seed=1)
    top = diagnosis.group(x[labels]).causes[0]
    assert (top.kind, top.elements) in {("density", ("lower_geom",)), ("radius", ("lower_geom",))}, top
    x, labels = responses(body, sequence, Defect(joint_stiffness(["elbow"], add=2.0)), seed=2)
    top = diagnosis.group(x[labels]).causes[0]
    assert (top.kind, top.elements, top.added) == ("stiffness", ("elbow",), True), top
    assert abs(top.change - 2.0) <= 0.6 and top.size.endswith("N m/rad")


def test_candidate_causes_cover_every_kind_and_each_kind_at_once(arm):
    body = arm[0]
    causes = candidate_causes(body)
    assert causes["gear/elbow_motor"] == ("gear", ("elbow_motor",), False)
    assert causes["stiffness/elbow"] == ("stiffness", ("elbow",), True)  # stiffness 0: added, not scaled
    assert causes["gear/*"] == ("gear", ("shoulder_motor", "elbow_motor"), False)
    assert {k.split("/")[0] for k in causes} == {"gear", "damping", "stiffness", "density", "radius", "length",
                                                 "friction"}
    assert "stiffness/*" not in causes  # nothing to scale
    # a limb: the upper arm and what hangs from it is the whole arm, already "every"; nothing else has two
    assert set(candidate_causes(body, kinds=["gear"])) == {"gear/shoulder_motor", "gear/elbow_motor", "gear/*"}
    cheetah = candidate_causes(registry.body("cheetah"), kinds=["gear", "density"])
    assert cheetah["gear/bthigh+"] == ("gear", ("bthigh", "bshin", "bfoot"), False)  # the back leg
    assert cheetah["density/torso:"] == ("density", ("torso", "head"), False)  # the torso body's two geoms
    assert "gear/torso+" not in cheetah and "gear/bfoot+" not in cheetah  # = every gear; a single one
    with pytest.raises(ValueError, match="unknown \\['mass'\\]"):
        candidate_causes(body, kinds=["gear", "mass"])


def test_true_cause_reads_set_shifted_and_scaled_edits(arm):
    body = arm[0]
    assert true_cause(body, Defect(actuator_gear(["elbow_motor"], scale=0.8))) == Truth(
        "gear", ("elbow_motor",), pytest.approx(-0.2), False)
    assert true_cause(body, Defect(geom_radius(["upper_geom"], value=0.05))).change == pytest.approx(0.25)
    assert true_cause(body, Defect(joint_damping(["elbow"], add=0.1))).change == pytest.approx(1.0)
    assert true_cause(body, Defect(joint_stiffness(["elbow"], add=3.0))) == Truth("stiffness", ("elbow",), 3.0, True)


def test_assess_counts_kind_element_and_change_of_the_first_right_kind():
    truth = Truth("gear", ("a", "b"), -0.2, False)
    found = Finding((Cause("damping", ("a",), 0.5, 0.6), Cause("gear", ("a",), -0.25, 0.3),
                     Cause("gear", ("c",), -0.2, 0.1)), confidence=1.0)
    assert assess(found, truth) == {"kind": False, "element": False, "change": False}
    assert assess(found, truth, top=3) == {"kind": True, "element": True, "change": True}  # -0.25: within 30%
    assert not assess(found, Truth("gear", ("a",), -0.1, False), top=3)["change"]  # -0.25 vs -0.1: not
    assert str(found.causes[1]) == "gear of a -25%"
    assert str(Cause("radius", ("a", "b"), 0.1, 1.0, every=True)) == "every radius +10%"
    assert str(Cause("gear", ("a", "b"), -0.1, 1.0)) == "gear of a+b -10%"
    assert str(Finding(found.causes, confidence=CONFIDENT - 0.01)) == "no single cause"


def test_the_screening_writes_the_flagged_systems_diagnosis(arm, tmp_path):
    from intersad.screening import screen

    body, sequence, diagnosis = arm
    fleet = registry.make_fleet({"body": body, "defect": Defect(actuator_gear(["elbow_motor"], scale=0.7)),
                                 "horizon": 5, "obs_noise": 0.02}, num_systems=40, anomaly_ratio=0.2, seed=3)
    method = Method("probe", sequence, registry.build("detector", "iforest"), "response")
    found = screen(fleet, method, tmp_path, labels=fleet.labels.tolist(), diagnosis=diagnosis)
    with open(tmp_path / "diagnosis.csv") as f:
        rows = list(csv.DictReader(f))
    assert list(rows[0]) == ["system", "rank", "cause", "change", "confidence", "alternatives"]
    flagged = int(found["flagged"].sum())
    group_of = len(found["diagnosis"]["group_of"])
    assert rows[0]["system"].startswith(f"flagged group ({group_of} of {flagged}") and len(rows) == 1 + flagged
    assert set(found["diagnosis"]["group_of"]) == {r["system"] for r in rows[1:] if r["cause"] != "no single cause"}
    assert [int(r["rank"]) for r in rows[1:]] == sorted(int(r["rank"]) for r in rows[1:])  # in rank order
    assert rows[0]["cause"] == "gear of elbow_motor" and -0.39 <= float(rows[0]["change"]) <= -0.21  # truth: -0.3
    assert set(found["diagnosis"]["systems"]) == {r["system"] for r in rows[1:]}
    assert (tmp_path / "diagnosis.png").stat().st_size > 1000


def test_bad_settings_and_responses_are_named(arm):
    body, sequence, diagnosis = arm
    with pytest.raises(ValueError, match="num_systems=0 must be an int >= 1"):
        Diagnosis(body, sequence, num_systems=0)
    with pytest.raises(ValueError, match="null_systems=5 must be an int >= 20"):
        Diagnosis(body, sequence, null_systems=5)
    with pytest.raises(TypeError, match="expected a Body"):
        Diagnosis("arm", sequence)
    with pytest.raises(ValueError, match="responses must be \\[systems >= 1, 20\\].*got shape \\(3, 7\\)"):
        diagnosis.systems(np.zeros((3, 7)))
    with pytest.raises(ValueError, match="got shape \\(0, 20\\)"):
        diagnosis.group(np.zeros((0, 20)))
