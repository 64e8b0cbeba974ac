"""Label-free measures of how revealing a probe is of a body's defects: the detectability of random
perturbations of the nominal body (``SensitivityProxy``, InterSAD-T) and of each single part
(``PartSensitivity``). (A sensor's signal-to-noise, InterSAD-R's: ``intersad.signal_to_noise``.)

SEN neutralises how normal systems differ (initial states, noise); nothing in it keeps the probe
sensitive to how a *body* differs, and a probe that makes every system respond alike, defective or
not, is one of its minima. In simulation the nominal body is known, so a probe's sensitivity can be
measured without any defect or label of a test fleet: build a *proxy fleet* of nominal systems of
which a share carries generic random perturbations of every physical parameter (capsule radii,
geom densities, actuator gears, joint dampings), probe it, and ask how well a detector finds the
perturbed ones (ROC-AUC). Those perturbations are drawn here, from the nominal spec alone.

Neither reads a test fleet: their only labels are the perturbations they drew themselves.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np
from scipy.stats import norm

from intersad.body_contract import as_body
from intersad.defect_edits import Defect, SpecEdit
from intersad.detectors import as_detector, fit_scores, seeded
from intersad.evaluation import probe
from intersad.features import features
from intersad.fleet import FleetEnv
from intersad.metrics import roc_auc

KINDS = ("radius", "density", "gear", "damping")  # the perturbation kinds, in the order they are drawn


class NoElement(ValueError):
    """A proxy whose ranges perturb nothing of its body (no element of any kind asked for)."""


@dataclass(frozen=True)
class PerturbationRanges:
    """Multiplicative ranges ``(low, high)`` of the proxy's perturbations, drawn uniformly per element.

    Defaults: every capsule radius x U(.95, 1.05), every geom density x U(.8, 1.25), every
    actuator gear x U(.85, 1.15), every joint damping x U(.5, 2). ``None`` leaves a kind untouched.
    """

    radius: tuple[float, float] | None = (0.95, 1.05)
    density: tuple[float, float] | None = (0.8, 1.25)
    gear: tuple[float, float] | None = (0.85, 1.15)
    damping: tuple[float, float] | None = (0.5, 2.0)

    def __post_init__(self):
        for name in KINDS:
            r = getattr(self, name)
            if r is not None and not (len(r) == 2 and 0 < r[0] <= r[1]):
                raise ValueError(f"PerturbationRanges.{name}={r!r} must be None or (low, high) with 0 < low <= high")


def _targets(spec: mujoco.MjSpec) -> dict[str, tuple[str, str, list[str]]]:
    """The named elements each perturbation kind edits on this spec."""
    capsule = int(mujoco.mjtGeom.mjGEOM_CAPSULE)
    return {
        "radius": ("geom", "radius", [g.name for g in spec.geoms if g.name and g.type == capsule]),
        "density": ("geom", "density", [g.name for g in spec.geoms if g.name and np.isnan(g.mass)]),
        "gear": ("actuator", "gear", [a.name for a in spec.actuators if a.name]),
        "damping": ("joint", "damping", [j.name for j in spec.joints
                                         if j.name and j.type != mujoco.mjtJoint.mjJNT_FREE and j.damping[0] > 0]),
    }


def random_perturbation(body, rng: np.random.Generator, ranges: PerturbationRanges = PerturbationRanges(),
                        name: str = "perturbation") -> Defect:
    """A ``Defect`` scaling each targeted element of ``body``'s nominal spec by its own uniform draw."""
    edits = []
    for kind_name, (kind, field, names) in _targets(body.spec()).items():
        r = getattr(ranges, kind_name)
        if r is None:
            continue
        for element, scale in zip(names, rng.uniform(r[0], r[1], size=len(names))):
            edits.append(SpecEdit(kind, field, (element,), scale=float(scale)))
    return Defect(*edits, name=name)


class SensitivityProxy:
    """How revealing a probe is, label-free: the mean ROC-AUC with which a detector finds randomly
    perturbed bodies among nominal ones, one random defect at a time, under the best of
    ``detectors`` (so a probe and the detector that reads it are chosen together).

    A random defect is one draw of one perturbation kind of ``ranges`` (radius, density, gear,
    damping; a kind the body has no element of is left out), carried by ``per_group`` identical
    systems, as a real defect is carried by all the defective systems alike: detectors behave
    differently on a cluster of identical anomalies than on scattered ones (LOF misses a cluster
    larger than its neighbourhood), so the proxy must ask the question the test asks. Each kind
    gets ``draws`` random defects. One fleet holds ``num_normal`` nominal systems and every group;
    a probe runs once over the whole fleet, and each group is scored on the nominal systems plus its
    own (by default 450 + 50: the test protocol's 10%). Scoring groups apart keeps an easy kind
    (joint damping is revealed by almost any probe) from drowning the others.

    A proxy pickles as its arguments and rebuilds its fleet when unpickled (the same scores), so a
    search can score candidates in worker processes (``intersad.workers.ScorePool``).

    Args:
        body: a ``Body``.
        detectors: ``{name: detector}``, the unfitted detectors the probe is scored with.
        surrogates: ``{name: detector}`` fitted in place of ``detectors[name]`` on the proxy: a faster
            detector of the same kind (``components.detectors.BatchIForest`` for ``IForest``, ~10x
            faster). A fit is most of a score (cheetah: 8 groups' fits against a 0.12 s probe); the
            choice made is still named by, and tested with, ``detectors[name]``.
        seed: draws the perturbations, their placement, initial states and noise.
        parts: the weight of ``PartSensitivity`` (every single part's predicted visibility) in the
            score, beside the groups' mean ROC-AUC: the groups perturb every element of a kind at
            once, and a probe that reveals "every gear a little off" need not reveal one weak motor.
            0: the groups alone.
        part_systems, part_reference, part_tail: its ``num_systems``, ``reference`` and ``tail``.
        fleet_kwargs: ``FleetEnv`` settings; give the test protocol's (``obs_noise``,
            ``control_timestep``, ``reset``, ``mass``, ``horizon``) so the proxy asks about the probe
            the test will run.
    """

    def __init__(self, body, *, ranges: PerturbationRanges = PerturbationRanges(), num_normal: int = 450,
                 per_group: int = 50, draws: int = 2, detectors: dict, surrogates: dict | None = None,
                 feature: str = "state", seed: int = 0, parts: float = 0.0, part_systems: int = 32,
                 part_reference: int | np.ndarray = 16, part_tail: float = 1.0, **fleet_kwargs):
        if num_normal < 1 or per_group < 1 or draws < 1:
            raise ValueError(f"SensitivityProxy needs num_normal, per_group and draws >= 1, "
                             f"got {num_normal}, {per_group}, {draws}")
        if not 0 <= parts <= 1:
            raise ValueError(f"SensitivityProxy: parts={parts} must be a weight in [0, 1]")
        self.parts, self.part_sensitivity = float(parts), None
        if parts > 0:
            self.part_sensitivity = PartSensitivity(body, num_systems=part_systems, reference=part_reference,
                                                    feature=feature, tail=part_tail, seed=seed, **fleet_kwargs)
            part_reference = self.part_sensitivity.reference  # a rebuilt proxy does not measure it again
        self._arguments = dict(body=body, ranges=ranges, num_normal=num_normal, per_group=per_group, draws=draws,
                               detectors=detectors, surrogates=surrogates, feature=feature, seed=seed, parts=parts,
                               part_systems=part_systems, part_reference=part_reference, part_tail=part_tail,
                               **fleet_kwargs)
        detectors = {name: as_detector(d) for name, d in dict(detectors).items()}
        if not detectors:
            raise ValueError("SensitivityProxy needs at least one detector (field 'detectors')")
        surrogates = dict(surrogates or {})
        unknown = sorted(set(surrogates) - set(detectors))
        if unknown:
            raise ValueError(f"SensitivityProxy: surrogates {unknown} stand in for no detector of {sorted(detectors)}")
        # seeded once: a fit draws from its random_state afresh, so every call fits alike
        fitted = {name: seeded(surrogates.get(name, d), seed) for name, d in detectors.items()}
        body = as_body(body)
        targets = _targets(body.spec())
        kinds = [k for k in KINDS if getattr(ranges, k) and targets[k][2]]
        if not kinds:
            raise NoElement(f"SensitivityProxy: body {body.name!r} has no element that {ranges} perturbs")
        rng = np.random.default_rng([seed, 7919])
        systems, group_of, self.groups = [None] * num_normal, [-1] * num_normal, []
        for kind in kinds:
            only = PerturbationRanges(**{n: (getattr(ranges, n) if n == kind else None) for n in KINDS})
            for d in range(draws):
                defect = random_perturbation(body, rng, only, name=f"proxy_{kind}_{d}")
                systems += [defect] * per_group
                group_of += [len(self.groups)] * per_group
                self.groups.append(f"{kind}/{d}")
        order = rng.permutation(len(systems))  # no group sits in a block of probing slots
        self.fleet = FleetEnv(body, [systems[i] for i in order], seed=seed, **fleet_kwargs)
        self.group_of = np.asarray(group_of)[order]
        self.detectors, self.fitted, self.feature, self.seed = detectors, fitted, feature, seed
        self._rows = [np.flatnonzero((self.group_of == -1) | (self.group_of == g)) for g in range(len(self.groups))]

    def __reduce__(self):
        return _rebuild, (self._arguments,)

    def scores(self, policy) -> dict[str, dict[str, float]]:
        """``{detector: {"kind/draw": ROC-AUC}}`` under ``policy`` (same initial states and noise every call)."""
        self.fleet.set_seed(self.seed)
        x = features(probe(self.fleet, policy), kind=self.feature)
        return {name: {group: roc_auc(self.group_of[rows] == g, fit_scores(detector, x[rows]))
                       for g, (group, rows) in enumerate(zip(self.groups, self._rows))}
                for name, detector in self.fitted.items()}

    def best_detector(self, policy) -> tuple[str, float]:
        """The detector that reads ``policy``'s probe best, and the proxy's score with it: its mean
        ROC-AUC over the groups, with ``parts`` the weight of ``PartSensitivity``'s mean in its place."""
        best, means = best_reader(policy, [self])
        if self.part_sensitivity is None:
            return best, means[best]
        return best, (1 - self.parts) * means[best] + self.parts * self.part_sensitivity(policy)

    def __call__(self, policy) -> float:
        """The proxy's score under the best detector (``best_detector``): higher = more revealing."""
        return self.best_detector(policy)[1]


def best_reader(policy, proxies) -> tuple[str, dict[str, float]]:
    """The detector that reads a found probe best, chosen after its search (label-free): of the
    ``proxies``' detectors, the one with the highest groups' mean ROC-AUC over every proxy (a seed's
    search proxy and its validators, fitted with the candidates themselves); ties: the first listed.
    Returns ``(name, {name: mean})``. The search keeps its own detectors; a detector chosen with the
    probe steers the search elsewhere, one chosen for the probe found does not."""
    groups: dict[str, list[float]] = {}
    for proxy in proxies:
        for name, scores in proxy.scores(policy).items():
            groups.setdefault(name, []).append(float(np.mean(list(scores.values()))))
    means = {name: float(np.mean(values)) for name, values in groups.items()}
    return max(means, key=means.get), means


def _rebuild(arguments: dict) -> SensitivityProxy:
    return SensitivityProxy(**arguments)


# One small step of every physical parameter of one element (multiplicative; a joint without
# stiffness gets an additive one). Only the direction matters: each part's shift is compared with
# its own under random probes, which cancels the step's size to first order.
PART_STEPS = {"gear": 1.3, "damping": 1.5, "stiffness": 1.5, "density": 1.5, "radius": 1.15}
_ADDED_STIFFNESS = 1.0  # N m / rad, for a joint of stiffness 0


def body_parts(body) -> dict[str, SpecEdit]:
    """``{"kind/element": edit}``: one small step of each single parameter ``PartSensitivity`` measures:
    every actuator's gear, every damped joint's damping, every hinge or slide joint's stiffness (of the
    damped joints), every geom's density (of those with no explicit mass, the world's left out) and
    every capsule's radius."""
    spec = as_body(body).spec()
    capsule = int(mujoco.mjtGeom.mjGEOM_CAPSULE)
    parts = {f"gear/{a.name}": SpecEdit("actuator", "gear", (a.name,), scale=PART_STEPS["gear"])
             for a in spec.actuators if a.name}
    for j in spec.joints:
        if j.name and j.type != mujoco.mjtJoint.mjJNT_FREE and j.damping[0] > 0:
            parts[f"damping/{j.name}"] = SpecEdit("joint", "damping", (j.name,), scale=PART_STEPS["damping"])
            parts[f"stiffness/{j.name}"] = (
                SpecEdit("joint", "stiffness", (j.name,), scale=PART_STEPS["stiffness"]) if j.stiffness[0] > 0
                else SpecEdit("joint", "stiffness", (j.name,), add=_ADDED_STIFFNESS))
    world = spec.worldbody
    for g in spec.geoms:
        if not g.name or g.parent == world:
            continue
        if np.isnan(g.mass):
            parts[f"density/{g.name}"] = SpecEdit("geom", "density", (g.name,), scale=PART_STEPS["density"])
        if g.type == capsule:
            parts[f"radius/{g.name}"] = SpecEdit("geom", "radius", (g.name,), scale=PART_STEPS["radius"])
    return parts


class PartSensitivity:
    """How revealing a probe is of a change to any *one* part of the body, label-free and without a
    detector: for every single parameter of ``body_parts`` (one actuator's gear, one joint's damping
    or stiffness, one geom's density or radius), the predicted ROC-AUC of a defect of that part alone.

    A defect of one part moves the response of every system that carries it alike, by ``d``. Against
    the normal systems' spread ``sigma`` (initial states and observation noise, per response
    coordinate) it shows by ``s = sum(d^2 / sigma^2)``, measured by a paired design: ``num_systems``
    nominal systems and, for every part, as many with that part changed by a small step
    (``PART_STEPS``), each pair from the same initial state (``FleetEnv(paired=...)``), so ``d`` is
    the body's effect alone. ``s`` is then compared with its median ``s_ref`` under ``reference``
    uniform random probes: a defect calibrated to what random probing reveals (the median ROC-AUC
    of random probes .7, as the shipped defect sets are) then has the predicted ROC-AUC
    ``Phi(z_.7 sqrt(s / s_ref))`` under this probe: .7 for the median random probe, rising with
    ``s / s_ref`` and saturating at 1, so the mean over parts rewards the parts a probe reveals
    worst. (On cheetah's single-part defects and searched probes it matched iForest's ROC-AUC to
    a few hundredths; docs/method.md.)

    Args:
        body: a ``Body``.
        num_systems: the nominal systems, and the systems per part (the fleet: ``(1 + parts) x``).
        reference: random probes whose median calibrates every part (drawn from ``seed``), or the
            medians ``[parts]`` themselves.
        parts: ``{name: edit}`` (default ``body_parts(body)``).
        feature: the response kind (``intersad.features``).
        tail: the score is the mean over this share of the parts, the worst revealed (1: all of them).
        seed: the initial states and the reference probes.
        fleet_kwargs: the test protocol's ``FleetEnv`` settings (``obs_noise`` is added to the spread,
            not drawn: it would only blur ``d``).
    """

    def __init__(self, body, *, num_systems: int = 32, reference: int | np.ndarray = 16, parts: dict | None = None,
                 feature: str = "response", tail: float = 1.0, seed: int = 0, obs_noise: float = 0.0,
                 **fleet_kwargs):
        if num_systems < 2:
            raise ValueError(f"PartSensitivity needs num_systems >= 2, got {num_systems}")
        if not 0 < tail <= 1:
            raise ValueError(f"PartSensitivity: tail={tail} must be a share in (0, 1]")
        self.tail = float(tail)
        body = as_body(body)
        self.parts = dict(body_parts(body) if parts is None else parts)
        if not self.parts:
            raise NoElement(f"PartSensitivity: body {body.name!r} has no part to change")
        systems = [None] * num_systems + [Defect(e, name=n) for n, e in self.parts.items() for _ in range(num_systems)]
        self.fleet = FleetEnv(body, systems, obs_noise=0.0, paired=num_systems, seed=seed, **fleet_kwargs)
        self.num_systems, self.feature, self.noise, self.seed = num_systems, feature, float(obs_noise), seed
        if np.ndim(reference) == 0:
            import torch

            from intersad.probes import OpenLoopSequence

            generator = torch.Generator().manual_seed(int(seed))
            draws = [OpenLoopSequence(torch.rand(self.fleet.horizon, body.action_dim, generator=generator) * 2 - 1)
                     for _ in range(int(reference))]
            reference = np.median([self.visibility(p) for p in draws], axis=0)
        self.reference = np.asarray(reference, dtype=np.float64)
        self._arguments = dict(body=body, num_systems=num_systems, reference=self.reference, parts=self.parts,
                               feature=feature, tail=tail, seed=seed, obs_noise=obs_noise, **fleet_kwargs)

    def __reduce__(self):  # rebuilt where unpickled, its reference kept (not measured again)
        return _rebuild_parts, (self._arguments,)

    def visibility(self, policy) -> np.ndarray:
        """``[parts]``: ``s = sum(d^2 / sigma^2)`` of each part's step under ``policy``."""
        self.fleet.set_seed(self.seed)
        x = features(probe(self.fleet, policy), kind=self.feature).reshape(1 + len(self.parts), self.num_systems, -1)
        spread = x[0].var(axis=0, ddof=1) + self.noise ** 2 + 1e-12
        return ((x[1:] - x[:1]).mean(axis=1) ** 2 / spread).sum(axis=1)

    def scores(self, policy) -> dict[str, float]:
        """``{part: predicted ROC-AUC}`` of a defect of that part alone, calibrated to random probing's .7."""
        ratio = self.visibility(policy) / np.maximum(self.reference, 1e-12)
        return dict(zip(self.parts, norm.cdf(_Z70 * np.sqrt(ratio)).tolist()))

    def __call__(self, policy) -> float:
        """The mean predicted ROC-AUC over the weakest ``tail`` share of the parts: higher = more
        revealing of every part."""
        scores = np.sort(list(self.scores(policy).values()))
        return float(scores[: max(1, int(round(self.tail * len(scores))))].mean())


_Z70 = float(norm.ppf(0.7))  # a defect random probing reveals at .7 sits .52 sigma out


def _rebuild_parts(arguments: dict) -> PartSensitivity:
    return PartSensitivity(**arguments)
