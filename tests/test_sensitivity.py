"""The sensitivity proxy: its perturbations touch what they say, its score measures what it says."""

import json
import pickle
import sys
from pathlib import Path

import mujoco
import numpy as np
import pytest
import torch

from benchmarks.calibrate_proxy import widened, width_at
from components import registry
from components.bodies import CHEETAH
from components.detectors import LOF, BatchIForest, IForest
from intersad.probes import OpenLoopSequence, SharedRandomSequence
from intersad.sensitivity import (
    PartSensitivity,
    PerturbationRanges,
    SensitivityProxy,
    best_reader,
    body_parts,
    random_perturbation,
)
from tests.scripts import run_command

ROOT = Path(__file__).resolve().parents[1]

OFF = dict(radius=None, density=None, gear=None, damping=None)


def _params(model: mujoco.MjModel) -> dict[str, np.ndarray]:
    return {"geom_size": model.geom_size.copy(), "body_mass": model.body_mass.copy(),
            "actuator_gear": model.actuator_gear.copy(), "dof_damping": model.dof_damping.copy(),
            "geom_friction": model.geom_friction.copy(), "jnt_stiffness": model.jnt_stiffness.copy()}


@pytest.mark.parametrize("kind, changed", [("radius", {"geom_size", "body_mass"}), ("density", {"body_mass"}),
                                           ("gear", {"actuator_gear"}), ("damping", {"dof_damping"})])
def test_a_kind_perturbs_its_parameters_only_and_within_range(kind, changed):
    low, high = getattr(PerturbationRanges(), kind)
    defect = random_perturbation(CHEETAH, np.random.default_rng(0), PerturbationRanges(**{**OFF, kind: (low, high)}))
    assert defect.edits and all(e.scale is not None and low <= e.scale <= high for e in defect.edits)
    assert len({e.scale for e in defect.edits}) == len(defect.edits)  # one draw per element
    nominal, perturbed = _params(CHEETAH.compile()), _params(CHEETAH.compile(defect))
    moved = {k for k in nominal if not np.array_equal(nominal[k], perturbed[k])}
    assert moved == changed


def test_draws_depend_on_the_generator():
    a = random_perturbation(CHEETAH, np.random.default_rng(0))
    b = random_perturbation(CHEETAH, np.random.default_rng(1))
    assert a.edits != b.edits and len(a.edits) == len(b.edits)


def test_proxy_measures_how_visible_its_perturbations_are():
    probe = SharedRandomSequence(10, 6, seed=0)
    kw = dict(num_normal=150, per_group=15, obs_noise=0.02, seed=4, detectors={"iforest": IForest()})
    strong = SensitivityProxy(CHEETAH, ranges=PerturbationRanges(**{**OFF, "gear": (0.3, 0.5), "damping": (4.0, 6.0)}),
                              **kw)
    unit = PerturbationRanges(radius=(1, 1), density=(1, 1), gear=(1, 1), damping=(1, 1))
    none = SensitivityProxy(CHEETAH, ranges=unit, draws=1, **kw)
    assert strong.groups == ["gear/0", "gear/1", "damping/0", "damping/1"]
    assert none.groups == ["radius/0", "density/0", "gear/0", "damping/0"]
    assert sorted(np.bincount(strong.group_of + 1)) == [15, 15, 15, 15, 150]
    assert min(strong.scores(probe)["iforest"].values()) > 0.9  # gear x0.4, damping x5: plain to see
    assert abs(none(probe) - 0.5) < 0.12  # nothing perturbed: chance
    assert strong(probe) == strong(probe)  # re-seeded: the same initial states and noise every call


def test_proxy_picks_the_detector_that_reads_the_probe_best():
    probe = SharedRandomSequence(10, 6, seed=1)
    proxy = SensitivityProxy(CHEETAH, num_normal=150, per_group=15, obs_noise=0.02, seed=2,
                             detectors={"iforest": IForest(), "lof": LOF()})
    scores = proxy.scores(probe)
    means = {d: np.mean(list(s.values())) for d, s in scores.items()}
    name, value = proxy.best_detector(probe)
    assert set(scores) == {"iforest", "lof"} and value == max(means.values()) == proxy(probe) and means[name] == value
    # pickled (as a worker process receives it), it rebuilds the same fleet: every score the same, to the bit
    assert pickle.loads(pickle.dumps(proxy)).scores(probe) == scores


def test_the_reader_of_a_found_probe_is_the_detector_best_over_every_proxy_ties_to_the_first():
    probe = SharedRandomSequence(10, 6, seed=1)
    proxies = [SensitivityProxy(CHEETAH, num_normal=150, per_group=15, obs_noise=0.02, seed=seed,
                                detectors={"iforest": IForest(), "lof": LOF()}) for seed in (2, 3)]
    name, means = best_reader(probe, proxies)
    each = [{d: np.mean(list(s.values())) for d, s in p.scores(probe).items()} for p in proxies]
    assert means == pytest.approx({d: (each[0][d] + each[1][d]) / 2 for d in ("iforest", "lof")}, abs=1e-12)
    assert name == max(means, key=means.get) and means["iforest"] != means["lof"]
    twins = SensitivityProxy(CHEETAH, num_normal=150, per_group=15, obs_noise=0.02, seed=2,
                             detectors={"b": IForest(), "a": IForest()})  # seeded alike: the same scores
    name, means = best_reader(probe, [twins])
    assert means["a"] == means["b"] and name == "b"  # a tie: the first listed


def test_a_surrogate_is_fitted_in_its_detectors_place_and_the_choice_keeps_the_detectors_name():
    probe = SharedRandomSequence(10, 6, seed=1)
    kw = dict(num_normal=150, per_group=15, obs_noise=0.02, seed=2)
    plain = SensitivityProxy(CHEETAH, detectors={"iforest": IForest()}, **kw)
    fast = SensitivityProxy(CHEETAH, detectors={"iforest": IForest()}, surrogates={"iforest": BatchIForest()}, **kw)
    assert fast.best_detector(probe)[0] == "iforest" and fast.scores(probe) != plain.scores(probe)
    batch = SensitivityProxy(CHEETAH, detectors={"iforest": BatchIForest()}, **kw)
    assert fast.scores(probe) == batch.scores(probe)  # exactly what the surrogate itself scores
    with pytest.raises(ValueError, match=r"surrogates \['lof'\] stand in for no detector"):
        SensitivityProxy(CHEETAH, detectors={"iforest": IForest()}, surrogates={"lof": LOF()}, **kw)


def test_proxy_refuses_an_empty_fleet_or_no_kind():
    one = {"iforest": IForest()}
    with pytest.raises(ValueError, match="num_normal"):
        SensitivityProxy(CHEETAH, num_normal=0, detectors=one)
    with pytest.raises(ValueError, match="draws"):
        SensitivityProxy(CHEETAH, draws=0, detectors=one)
    with pytest.raises(ValueError, match="perturbs"):
        SensitivityProxy(CHEETAH, ranges=PerturbationRanges(**OFF), detectors=one)
    with pytest.raises(ValueError, match="detectors"):
        SensitivityProxy(CHEETAH, detectors={})
    with pytest.raises(TypeError, match="detector contract"):
        SensitivityProxy(CHEETAH, num_normal=5, per_group=1, detectors={"iforest": IForest(), "bogus": object()})
    with pytest.raises(ValueError, match="PerturbationRanges.gear"):
        PerturbationRanges(gear=(1.2, 0.8))


@pytest.mark.slow
def test_the_proxy_calibration_finds_the_width_of_the_target_median():
    assert widened("damping", 1) == (0.5, 2.0) and widened("damping", 2) == (0.25, 4.0)
    assert width_at(0.7, {1: 0.6, 4: 0.8}) == 2.0  # halfway on a log scale between 1 and 4
    assert width_at(0.7, {1: 0.8, 2: 0.9}) is None  # nothing brackets it
    out = run_command([sys.executable, "benchmarks/calibrate_proxy.py", "--body", "cheetah", "--widths", "1", "4",
                       "--sequences", "1"], timeout=300, cwd=ROOT)
    assert out.returncode == 0, out.stderr[-2000:]
    result = json.loads(out.stdout.strip().splitlines()[-1])
    assert set(result["kinds"]) == {"radius", "density", "gear", "damping"}
    radius = result["kinds"]["radius"]["widths"]
    assert radius["4.0"][0] > radius["1.0"][0]  # wider perturbations are easier to see


@pytest.mark.slow
def test_calibrate_proxy_reads_a_body_file_and_leaves_out_a_kind_it_lacks(tmp_path):
    from tests.test_screening import write_arm

    arm = write_arm(tmp_path / "arm.xml")
    arm.write_text(arm.read_text().replace('damping="0.1"', 'damping="0"'))  # no damped joint
    args = [sys.executable, "benchmarks/calibrate_proxy.py", "--body", str(arm), "--widths", "1", "4",
            "--sequences", "1", "--num-normal", "45", "--per-group", "5"]
    refused = run_command(args, timeout=300, cwd=ROOT)
    assert refused.returncode == 2 and "--obs-noise is needed" in refused.stderr
    out = run_command(args + ["--obs-noise", "0.01"], timeout=300, cwd=ROOT)
    assert out.returncode == 0, out.stderr[-2000:]
    assert "damping  the body has no element of this kind" in out.stdout
    result = json.loads(out.stdout.strip().splitlines()[-1])
    assert set(result["kinds"]) == {"radius", "density", "gear"}
    assert all(len(v) == 1 for r in result["kinds"].values() for v in r["widths"].values())
    missing = run_command(args[:3] + [str(tmp_path / "none.xml"), "--obs-noise", "0.01"],
                          timeout=300, cwd=ROOT)
    assert missing.returncode == 2 and "none.xml" in missing.stderr


# ---------------------------------------------------------------------------- every single part
def test_body_parts_are_one_element_each_of_every_kind():
    parts = body_parts(CHEETAH)
    spec = CHEETAH.spec()
    assert {n.split("/")[0] for n in parts} == {"gear", "damping", "stiffness", "density", "radius"}
    assert all(len(e.names) == 1 for e in parts.values())
    assert sum(n.startswith("gear/") for n in parts) == len(spec.actuators)
    assert "density/ground" not in parts and "radius/ground" not in parts  # the world's floor does not move
    # a joint without stiffness gets an additive step
    hopper = body_parts(registry.body("hopper"))["stiffness/knee"]
    assert hopper.add is not None and hopper.scale is None


def test_part_sensitivity_sees_a_motor_only_when_the_probe_drives_it():
    kw = dict(num_systems=8, reference=3, obs_noise=0.02, horizon=6, seed=0)
    parts = PartSensitivity(CHEETAH, **kw)
    still = OpenLoopSequence(torch.zeros(6, 6))  # no action: no gear can show
    drive = OpenLoopSequence(torch.zeros(6, 6).index_fill_(1, torch.tensor([0]), 1.0))  # bthigh's motor alone
    s_still, s_drive = parts.visibility(still), parts.visibility(drive)
    names = list(parts.parts)
    gear = [names.index(f"gear/{a}") for a in ("bthigh", "bshin", "fthigh")]
    assert np.allclose(s_still[gear], 0.0, atol=1e-12)
    assert s_drive[gear[0]] > 1e3 * max(s_drive[gear[1]], s_drive[gear[2]], 1e-12)
    scores = parts.scores(drive)
    assert scores["gear/bthigh"] > 0.9 and abs(parts.scores(still)["gear/bshin"] - 0.5) < 1e-9  # Phi(0)
    assert 0.5 <= parts(drive) <= 1.0
    # calibrated on random probing: the reference probes' median visibility reads .7 for every part
    rebuilt = pickle.loads(pickle.dumps(parts))
    np.testing.assert_array_equal(rebuilt.reference, parts.reference)
    np.testing.assert_array_equal(rebuilt.visibility(drive), s_drive)


def test_part_sensitivity_calls_the_reference_median_seventy():
    parts = PartSensitivity(CHEETAH, num_systems=6, reference=1, horizon=4, seed=3)
    generator = torch.Generator().manual_seed(3)  # the one reference probe, drawn as documented
    first = OpenLoopSequence(torch.rand(4, 6, generator=generator) * 2 - 1)
    assert np.allclose(list(parts.scores(first).values()), 0.7)


def test_the_proxy_weighs_the_parts_beside_the_groups():
    probe = SharedRandomSequence(10, 6, seed=0)
    kw = dict(num_normal=60, per_group=10, draws=1, obs_noise=0.02, seed=4, detectors={"iforest": BatchIForest()})
    groups = SensitivityProxy(CHEETAH, **kw)
    both = SensitivityProxy(CHEETAH, parts=0.25, part_systems=6, part_reference=2, **kw)
    assert both(probe) == pytest.approx(0.75 * groups(probe) + 0.25 * both.part_sensitivity(probe))
    assert pickle.loads(pickle.dumps(both))(probe) == both(probe)
    with pytest.raises(ValueError, match="parts=1.5"):
        SensitivityProxy(CHEETAH, parts=1.5, **kw)
