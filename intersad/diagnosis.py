"""Diagnosis: which change of the nominal body's parameters best explains what a flagged system did.

A screening says *which* systems are anomalous; the owner's next question is *what is wrong* with
them. In simulation the nominal body is known, the probe is known, and a defect is a change of
physical parameters, so the question is system identification under the probe that exposed it.
``Diagnosis`` simulates, once, the nominal body with every single parameter (one actuator's gear,
one joint's damping or stiffness, one geom's density, radius, length or friction, and each kind's
elements all at once) changed over a grid of sizes (``SCALES``), under the probe: a dictionary of
*response curves*, one per candidate cause. A system's response (or a group's mean response) is then
compared with every curve, in units of the normal systems' spread (their initial states and
observation noise, whitened), and the closest point of each curve gives that cause's size and
residual. Causes are ranked by residual (their probabilities: a Gaussian likelihood, softmax over
causes); the ``confidence`` that *some* single cause explains the response is the share of the far
tail of simulated normal systems (those a detector would flag by mistake) whose deviation the causes
explain less well, so a normal system flagged by chance reads as "no single cause".

Label-free: it reads the nominal body, the probe and the responses, never a label or the true defect.
"""

from __future__ import annotations

import logging
import warnings
from dataclasses import dataclass

import mujoco
import numpy as np
from torchrl import timeit

from intersad import keys
from intersad.body_contract import Body
from intersad.defect_edits import Defect, SpecEdit
from intersad.evaluation import probe, unstable_systems
from intersad.features import features
from intersad.fleet import FleetEnv

KINDS = ("gear", "damping", "stiffness", "density", "radius", "length", "friction")
# (kind, field) of each cause kind; a cause scales its elements (or, for a joint without stiffness, adds to it)
FIELDS = {"gear": ("actuator", "gear"), "damping": ("joint", "damping"), "stiffness": ("joint", "stiffness"),
          "density": ("geom", "density"), "radius": ("geom", "radius"), "length": ("geom", "length"),
          "friction": ("geom", "friction")}
# The sizes simulated per cause: factors of the nominal value, log-spaced from a third to ten times
# (the shipped defects reach x0.55 to x10); between two, a response is interpolated linearly.
SCALES = (0.33, 0.5, 0.7, 0.85, 1.0, 1.2, 1.5, 2.0, 3.0, 5.0, 10.0)
ADDED_STIFFNESS = (0.0, 0.5, 1.0, 2.0, 3.0, 5.0, 7.5, 10.0, 15.0, 25.0, 40.0)  # N m/rad, to a joint of stiffness 0
REFINED = 5  # a group's likeliest causes simulated again around their fitted sizes
REFINE_STEP = 0.04  # ... at their size divided and multiplied by 1 + this
TAIL = 0.1  # the share of normal systems farthest out that the confidence compares with (a detector's flagged)
CONFIDENT = 0.99  # below: "no single cause" (1% of the normal tail is fitted as well)


@dataclass(frozen=True)
class Cause:
    """One candidate explanation: ``kind`` of ``elements`` changed by ``change``: a relative change
    (``-0.2``: 20% less) or, where ``added`` (a joint with no stiffness), the amount added."""

    kind: str
    elements: tuple[str, ...]
    change: float
    probability: float
    added: bool = False
    every: bool = False  # the kind's elements all at once

    @property
    def where(self) -> str:
        """``"gear of bthigh"``, ``"gear of bthigh+bshin+bfoot"`` (a limb's), or ``"every radius"``."""
        return "every " + self.kind if self.every else f"{self.kind} of {'+'.join(self.elements)}"

    @property
    def size(self) -> str:
        """``"-20%"``, or ``"+1.5 N m/rad"`` where added."""
        return f"{self.change:+.3g} N m/rad" if self.added else f"{100 * self.change:+.0f}%"

    def __str__(self) -> str:
        return f"{self.where} {self.size}"


@dataclass(frozen=True)
class Finding:
    """The causes of one response, most likely first, and the confidence that one of them is the cause."""

    causes: tuple[Cause, ...]
    confidence: float

    @property
    def single_cause(self) -> bool:
        return self.confidence >= CONFIDENT

    def __str__(self) -> str:
        return str(self.causes[0]) if self.single_cause else "no single cause"


def candidate_causes(body: Body, kinds=KINDS) -> dict[str, tuple[str, tuple[str, ...], bool]]:
    """``{name: (kind, elements, added)}``: every single element of each kind the body has; then, for
    each limb (a body of the kinematic tree and the bodies below it, ``"gear/bthigh+"``) and each
    body of several geoms (``"density/torso:"``), its elements of a kind at once; then each kind's
    elements all at once (``"radius/*"``). Elements: named actuators (gear), damped hinge or slide
    joints (damping, stiffness: added where it is 0), moving geoms (density where their mass is not
    explicit, friction), capsules and cylinders (radius, length). A limb's elements change alike: a
    worn leg, a heavier limb."""
    unknown = set(kinds) - set(KINDS)
    if unknown:
        raise ValueError(f"kinds={list(kinds)}: unknown {sorted(unknown)}; known: {list(KINDS)}")
    spec, model = body.spec(), body.compile()  # the tree: which body each element sits on
    moving = [g for g in spec.geoms if g.name and g.parent != spec.worldbody]
    elongated = (mujoco.mjtGeom.mjGEOM_CAPSULE, mujoco.mjtGeom.mjGEOM_CYLINDER)
    damped = [j for j in spec.joints if j.name and j.type != mujoco.mjtJoint.mjJNT_FREE and j.damping[0] > 0]
    elements = {
        "gear": [(a.name, False) for a in spec.actuators if a.name],
        "damping": [(j.name, False) for j in damped],
        "stiffness": [(j.name, j.stiffness[0] == 0) for j in damped],
        "density": [(g.name, False) for g in moving if np.isnan(g.mass)],
        "radius": [(g.name, False) for g in moving if g.type in elongated],
        "length": [(g.name, False) for g in moving if g.type in elongated],
        "friction": [(g.name, False) for g in moving],
    }
    # the body (MuJoCo's id) each element sits on: a geom's, a joint's, a joint actuator's joint's
    joint_body = {model.joint(i).name: int(model.jnt_bodyid[i]) for i in range(model.njnt)}
    on = {**{model.geom(i).name: int(model.geom_bodyid[i]) for i in range(model.ngeom)}, **joint_body}
    for i in range(model.nu):
        if model.actuator_trntype[i] == mujoco.mjtTrn.mjTRN_JOINT:
            on[model.actuator(i).name] = int(model.jnt_bodyid[model.actuator_trnid[i][0]])
    below = {b: {b} for b in range(model.nbody)}  # each body and the bodies under it
    for b in range(model.nbody - 1, 0, -1):
        below[int(model.body_parentid[b])] |= below[b]
    out = {f"{k}/{name}": (k, (name,), added) for k in kinds for name, added in elements[k]}
    for k in kinds:  # the scaled ones only: a joint without stiffness cannot be scaled
        scaled = tuple(name for name, added in elements[k] if not added)
        seen = {scaled}
        for b in range(1, model.nbody):
            for tag, bodies in (("+", below[b]), (":", {b})):
                group = tuple(name for name in scaled if on.get(name) in bodies)
                if len(group) > 1 and group not in seen:
                    seen.add(group)
                    out[f"{k}/{model.body(b).name}{tag}"] = (k, group, False)
        if len(scaled) > 1:
            out[f"{k}/*"] = (k, scaled, False)
    return out


def _edit(kind: str, elements: tuple[str, ...], added: bool, size: float) -> SpecEdit:
    return SpecEdit(*FIELDS[kind], elements, **({"add": size} if added else {"scale": size}))


def _closest(y: np.ndarray, curves: np.ndarray, segments: np.ndarray | None = None):
    """Each response ``y [M, F]`` against each polyline of ``curves [C, G, F]`` (``segments [C, G-1]``:
    those to use, default all): the squared distance ``[M, C]`` to its closest point and that
    point's position ``[M, C]`` (fractional index into the G points)."""
    start, step = curves[:, :-1], np.diff(curves, axis=1)  # [C, G-1, F]
    length2 = np.maximum((step ** 2).sum(-1), 1e-12)
    along = np.einsum("mf,cgf->mcg", y, step) - (start * step).sum(-1)  # (y - start) . step
    t = np.clip(along / length2, 0.0, 1.0)
    near = (y ** 2).sum(-1)[:, None, None] - 2 * np.einsum("mf,cgf->mcg", y, start) + (start ** 2).sum(-1)
    residual = near - 2 * t * along + t ** 2 * length2  # |y - start - t step|^2
    if segments is not None:
        residual = np.where(segments, residual, np.inf)
    best = residual.argmin(-1)
    take = lambda a: np.take_along_axis(a, best[..., None], -1)[..., 0]  # noqa: E731
    return np.maximum(take(residual), 0.0), best + take(t)


def _interpolate(sizes: np.ndarray, position: float, added: bool) -> float:
    """The size at fractional index ``position`` of ``sizes``: linear where ``added``, else on a log scale."""
    i = min(int(position), len(sizes) - 2)
    a, b = (sizes[i], sizes[i + 1]) if added else (np.log(sizes[i]), np.log(sizes[i + 1]))
    size = a + (position - i) * (b - a)
    return float(size if added else np.exp(size))


class Diagnosis:
    """The response curves of every candidate cause under ``policy``, and the fits of responses to them.

    Args:
        body: the nominal ``Body``.
        policy: the probe the responses were taken with.
        feature: the response kind (``intersad.features``), as the screening's; ``encoder`` for "embedding".
        kinds: the cause kinds considered (``KINDS``).
        num_systems: systems per point of a curve, each from one of the same initial states (paired:
            a curve shows the body's change, not the draw of initial states).
        num_normal: nominal systems the normal spread is estimated from (plus ``obs_noise`` squared).
        null_systems: normal systems, with the fleet's noise, whose far tail (``TAIL``) calibrates the
            confidence.
        seed: initial states and noise draws.
        fleet_kwargs: the fleet's settings (``reset``, ``horizon``, ``control_timestep``...), as the
            screened fleet's.
    """

    def __init__(self, body: Body, policy, *, feature: str = "response", encoder=None, kinds=KINDS,
                 num_systems: int = 8, num_normal: int = 128, null_systems: int = 2000, seed: int = 0,
                 obs_noise: float = 0.0,
                 **fleet_kwargs):
        if not isinstance(body, Body):
            raise TypeError(f"body={body!r}: expected a Body (components.registry.body(name) resolves a shipped one)")
        for name, value, least in (("num_systems", num_systems, 1), ("num_normal", num_normal, 2),
                                   ("null_systems", null_systems, round(2 / TAIL))):
            if not (isinstance(value, int) and value >= least):
                raise ValueError(f"Diagnosis: {name}={value!r} must be an int >= {least}")
        self.causes = candidate_causes(body, kinds)
        if not self.causes:
            raise ValueError(f"Diagnosis: body {body.name!r} has no element of kinds {list(kinds)}")
        self.policy, self.feature, self.encoder = policy, feature, encoder
        n = num_systems
        # One fleet of curves: the nominal body, then every cause at every size but the nominal one.
        self._sizes = {name: np.array([s for s in (ADDED_STIFFNESS if added else SCALES)])
                       for name, (_, _, added) in self.causes.items()}
        systems = [None] * n
        for name, (kind, elements, added) in self.causes.items():
            for size in self._sizes[name]:
                if size != (0.0 if added else 1.0):
                    systems += [Defect(_edit(kind, elements, added, float(size)), name=name)] * n
        self._body, self._fleet_kwargs, self._seed, self._num_systems = body, fleet_kwargs, seed, n
        x, lost = self._paired_means(systems)
        normal = FleetEnv(body, [None] * num_normal, obs_noise=0.0, seed=seed + 1, **fleet_kwargs)
        x_normal = features(probe(normal, policy), kind=feature, encoder=encoder)
        self.mean = x_normal.mean(axis=0)
        # The normal spread: initial states (sampled) plus observation noise (known), whitened
        cov = np.cov(x_normal, rowvar=False) + (obs_noise ** 2 + 1e-10 * max(x_normal.var(), 1.0)) * np.eye(x.shape[1])
        values, vectors = np.linalg.eigh(cov)
        self._whiten = vectors / np.sqrt(values)  # x @ W: coordinates of unit normal spread
        # curves [C, G, F]: each cause's whitened shift of the response over its sizes (0 at the nominal
        # one), against the systems of the same initial states: the body's change alone, about the normal mean
        curves, valid, row = [], [], 1
        for name, (_, _, added) in self.causes.items():
            points, kept = [], []
            for size in self._sizes[name]:
                if size == (0.0 if added else 1.0):
                    points.append(np.zeros(x.shape[1])), kept.append(True)
                else:
                    points.append((x[row] - x[0]) @ self._whiten), kept.append(not lost[row])
                    row += 1
            curves.append(np.stack(points)), valid.append(kept)
        self._curves, valid = np.stack(curves), np.array(valid)
        self._segments = valid[:, :-1] & valid[:, 1:]  # [C, G-1]: segments between two stable points
        # The far tail of normal systems with the fleet's noise: what a detector flags by mistake
        held_out = FleetEnv(body, [None] * null_systems, obs_noise=obs_noise, seed=seed + 2, **fleet_kwargs)
        y = self._whitened(features(probe(held_out, policy), kind=feature, encoder=encoder))
        norm = (y ** 2).sum(-1)
        self._tail = y[norm >= np.quantile(norm, 1 - TAIL)]
        self._null_explained = self._explained(self._tail)[2]

    def _fit(self, y: np.ndarray):
        """Each response ``y [M, F]`` (whitened) against each curve: residual ``[M, C]`` at its closest
        point and that point's position ``[M, C]`` (fractional index into the cause's sizes)."""
        return _closest(y, self._curves, self._segments)

    def _explained(self, y: np.ndarray):
        """Residuals and positions (``_fit``) of ``y``, and the share of each row's squared deviation
        the best cause explains (``[M]``, in [0, 1])."""
        residual, position = self._fit(y)
        size = np.maximum((y ** 2).sum(-1), 1e-300)
        return residual, position, np.clip(1.0 - residual.min(-1) / size, 0.0, 1.0)

    def _confidence(self, explained: np.ndarray, count: int) -> np.ndarray:
        """``[M]``: the share of flagged-like normal systems (``count`` of them averaged, as the rows
        were) whose deviation the causes explain less well. The normal ones are the far tail of
        simulated normal systems, as those a detector flags by mistake are: it is their *direction*
        that a cause fits or not, whatever their size."""
        if count == 1:
            null = self._null_explained
        else:  # groups of `count` tail systems, averaged
            rng = np.random.default_rng(count)
            picks = rng.integers(0, len(self._tail), size=(len(self._null_explained), count))
            null = self._explained(self._tail[picks].mean(axis=1))[2]
        return (null[None, :] < explained[:, None]).mean(-1)

    def _size(self, name: str, position: float) -> float:
        return _interpolate(self._sizes[name], position, self.causes[name][2])

    def _ranked(self, residual: np.ndarray, sizes, weight: float, top: int) -> tuple[Cause, ...]:
        """The ``top`` causes of one response by ``residual [C]`` (their sizes ``sizes[c]``), each with
        its probability: a Gaussian likelihood of ``weight`` systems, softmax over causes."""
        log_like = -0.5 * weight * residual
        prob = np.exp(log_like - log_like.max())
        prob /= prob.sum()
        names, causes = list(self.causes), []
        for c in np.argsort(residual, kind="stable")[:top]:
            kind, elements, added = self.causes[names[c]]
            causes.append(Cause(kind, elements, sizes[c] if added else sizes[c] - 1.0, float(prob[c]), added,
                                names[c].endswith("/*")))
        return tuple(causes)

    def _findings(self, y: np.ndarray, weight: float, top: int) -> list[Finding]:
        residual, position, explained = self._explained(y)
        confidence = self._confidence(explained, int(weight))
        names = list(self.causes)
        return [Finding(self._ranked(residual[m], [self._size(n, p) for n, p in zip(names, position[m])], weight,
                                     top), float(confidence[m])) for m in range(len(y))]

    def systems(self, x: np.ndarray, top: int = 3) -> list[Finding]:
        """A ``Finding`` for each row of ``x [M, F]``: one system's response (``features`` of its probe)."""
        return self._findings(self._whitened(x), 1.0, top)

    def group(self, x: np.ndarray, top: int = 3) -> Finding:
        """The ``Finding`` of the rows of ``x`` as one group: their mean response, whose noise is
        the normal spread over ``len(x)``. Its ``REFINED`` likeliest causes are simulated again
        around their fitted sizes (``_refined``) and ranked on those residuals."""
        y = self._whitened(x).mean(axis=0, keepdims=True)
        weight = float(len(x))
        residual, position, explained = self._explained(y)
        names = list(self.causes)
        sizes = [self._size(n, p) for n, p in zip(names, position[0])]
        best = np.argsort(residual[0], kind="stable")[:REFINED]
        for c, (r, size) in zip(best, self._refined(y, [names[c] for c in best], [sizes[c] for c in best])):
            residual[0, c], sizes[c] = r, size
        return Finding(self._ranked(residual[0], sizes, weight, top),
                       float(self._confidence(explained, int(weight))[0]))

    def _refined(self, y: np.ndarray, names: list[str], sizes: list[float]) -> list[tuple[float, float]]:
        """``[(residual, size)]`` of ``y [1, F]`` against each named cause simulated at its fitted size
        and a step either side (divided and multiplied by ``1 + REFINE_STEP``): the dictionary's grid
        is coarse where causes of a like effect differ least."""
        n = self._num_systems
        around = [max(size, 1e-3) * (1 + REFINE_STEP) ** np.array([-1.0, 0.0, 1.0]) for size in sizes]
        systems = [None] * n + [Defect(_edit(*self.causes[name], float(a)), name=name)
                                for name, local in zip(names, around) for a in local for _ in range(n)]
        x, _ = self._paired_means(systems)
        curves = ((x[1:] - x[0]) @ self._whiten).reshape(len(names), 3, -1)  # [causes, 3 sizes, F]
        residual, position = _closest(y, curves)
        return [(float(residual[0, i]), _interpolate(local, position[0, i], self.causes[name][2]))
                for i, (name, local) in enumerate(zip(names, around))]

    def _paired_means(self, systems: list) -> tuple[np.ndarray, np.ndarray]:
        """``systems`` (the nominal body first, then each change, ``num_systems`` apiece, paired with
        the nominal ones' initial states) probed without noise: each block's mean response ``[blocks,
        F]``, and which blocks had a system go unstable ``[blocks]``."""
        n = self._num_systems
        td = self._probe_quietly(FleetEnv(self._body, systems, obs_noise=0.0, paired=n, seed=self._seed,
                                          **self._fleet_kwargs))
        x = features(td, kind=self.feature, encoder=self.encoder).reshape(len(systems) // n, n, -1).mean(axis=1)
        return x, unstable_systems(td).reshape(-1, n).any(axis=1)

    def _probe_quietly(self, fleet):
        """``probe(fleet, self.policy)``: bodies changed far enough go unstable, which MuJoCo says through
        absl and the fleet by a warning; the points they give are left out, the messages too."""
        absl, level = logging.getLogger("absl"), logging.getLogger("absl").level
        try:
            absl.setLevel(logging.ERROR)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", UserWarning)
                return probe(fleet, self.policy)
        finally:
            absl.setLevel(level)

    def responses(self, fleet, seed: int = 0) -> np.ndarray:
        """``[systems, F]``: every system of ``fleet`` probed once with this diagnosis's probe, in the
        fleet's order (a fleet flagged with another probe is probed again with this one)."""
        fleet.set_seed(seed)
        td = probe(fleet, self.policy)
        x = features(td, kind=self.feature, encoder=self.encoder)
        return _by_system(x, td.get(keys.SYSTEM_INDEX)[:, 0].numpy())

    def flagged(self, x: np.ndarray, top: int = 3) -> tuple[Finding, list[Finding], np.ndarray]:
        """What a screening reports of its flagged systems ``x``: the group's ``Finding``, each one's,
        and which of them the group is of: those with a single cause of their own (all of them if
        none has). A detector flags some normal systems too; left in, they would pull the group's
        mean response toward the nominal one and its estimated change toward 0."""
        each = self.systems(x)
        members = np.array([f.single_cause for f in each])
        members = members if members.any() else np.ones(len(each), dtype=bool)
        return self.group(x[members], top=top), each, members

    def _whitened(self, x) -> np.ndarray:
        x = np.asarray(x, dtype=np.float64)
        if x.ndim != 2 or x.shape[1] != self.mean.shape[0] or len(x) == 0:
            raise ValueError(f"Diagnosis: responses must be [systems >= 1, {self.mean.shape[0]}] "
                             f"({self.feature!r} features of this probe), got shape {x.shape}")
        return (x - self.mean) @ self._whiten


@dataclass(frozen=True)
class Truth:
    """What a shipped defect changed, in a diagnosis's terms: the kind, the elements and the change
    (relative, or added where the nominal value is 0) of its first edit."""

    kind: str
    elements: tuple[str, ...]
    change: float
    added: bool


def true_cause(body: Body, defect: Defect) -> Truth:
    """The ``Truth`` of ``defect`` on ``body`` (for measuring a diagnosis; a diagnosis never reads it)."""
    edit = defect.edits[0]
    field = "density" if edit.field == "mass" else edit.field
    kind = next((k for k, f in FIELDS.items() if f == (edit.kind, field)), None)
    if kind is None:
        raise ValueError(f"defect {defect.name!r}: its edit {edit!r} is of no diagnosis kind {list(KINDS)}")
    spec = body.spec()
    before = edit.read(spec)[0]
    defect.apply(spec)
    after = edit.read(spec)[0]
    if before is None or after is None:
        raise ValueError(f"defect {defect.name!r}: {edit!r} sets a value the nominal body does not have")
    added = before == 0
    return Truth(kind, edit.names, after - before if added else after / before - 1.0, added)


def assess(finding: Finding, truth: Truth, top: int = 1) -> dict[str, bool]:
    """Whether ``finding`` names the truth among its first ``top`` causes: ``kind`` (the right kind),
    ``element`` (the right kind, on elements the defect changed) and, for the first cause that has
    the right kind, ``change`` (within 30% of the true change)."""
    causes = finding.causes[:top]
    kind = [c for c in causes if c.kind == truth.kind]
    element = [c for c in kind if set(c.elements) <= set(truth.elements)]
    return {"kind": bool(kind), "element": bool(element),
            "change": bool(kind) and abs(kind[0].change - truth.change) <= 0.3 * abs(truth.change)}


def measure(diagnosis: Diagnosis, method, fleet, truth: Truth | None, single_part: bool, seed: int = 0) -> dict:
    """How well ``diagnosis`` names ``truth`` on one labelled test ``fleet`` probed by ``method`` (the
    recipes' and ``benchmarks/diagnosis.py``'s measure; labels and truth are read to measure only):

    - ``group``, ``confidence``: the flagged systems' diagnosis as a group, what a screening reports;
    - ``top1``, ``top3``, ``change``: the truly defective systems' group names the right kind (for a
      ``single_part`` defect, kind and element) first / among its first three, and the right kind's
      change within 30% of the truth;
    - ``systems``: the share of truly defective systems whose own top 3 has the right kind and element;
    - ``flagged_normal``, ``no_single_cause``: the normal systems the detector flagged, and how many of
      them are diagnosed "no single cause";
    - ``seconds``: probing, flagging and diagnosing the fleet's flagged systems.

    With ``truth`` None (a defect of no diagnosis kind, ``true_cause``) the truth's measures are None.
    """
    from intersad.screening import fit_and_flag

    clock = timeit("diagnosis/measure").start()
    fleet.set_seed(seed)
    td = probe(fleet, method.policy(0))
    _, flags, _ = fit_and_flag(td, method, seed)
    order = td.get(keys.SYSTEM_INDEX)[:, 0].numpy()  # probing slot -> system
    flagged, labels = np.zeros(len(order), dtype=bool), np.zeros(len(order), dtype=bool)
    flagged[order], labels[order] = flags, td.get(keys.LABEL)[:, 0].numpy()
    x = diagnosis.responses(fleet, seed) if diagnosis.policy is not method.policy(0) else _by_system(
        features(td, kind=method.feature, encoder=method.encoder), order)
    found, each, _ = diagnosis.flagged(x[flagged]) if flagged.any() else (None, [], None)
    seconds = clock.elapsed()
    mistaken = [f for f, normal in zip(each, ~labels[flagged]) if normal]  # the flagged normal systems'
    row = dict(group=str(found) if found else "nothing flagged", confidence=found.confidence if found else None,
               truth=None, top1=None, top3=None, change=None, systems=None, flagged=int(flagged.sum()),
               flagged_normal=len(mistaken), no_single_cause=sum(not f.single_cause for f in mistaken), seconds=seconds)
    if truth is not None and labels.any():
        truly = diagnosis.group(x[labels])
        key = "element" if single_part else "kind"
        top1, top3 = assess(truly, truth), assess(truly, truth, top=3)
        row.update(truth=f"{truth.kind} {truth.change:+.3g}{' added' if truth.added else ''} ({len(truth.elements)})",
                   top1=top1[key], top3=top3[key], change=top1["kind"] and top1["change"],
                   systems=float(np.mean([assess(f, truth, top=3)["element"] for f in diagnosis.systems(x[labels])])))
    return row


def _by_system(x: np.ndarray, order: np.ndarray) -> np.ndarray:
    out = np.empty_like(x)
    out[order] = x
    return out


def random_probe(horizon: int, action_dim: int, seed: int = 0):
    """A diagnosis probe of its own: a uniform random action sequence in [-1, 1], drawn from ``seed``
    (``benchmarks/diagnosis.py --diagnosis-probe random``). The screening's own probe diagnoses by
    default: on the shipped defects the two did about as well (docs/results.md, "Diagnosis")."""
    import torch

    from intersad.probes import OpenLoopSequence

    return OpenLoopSequence(torch.rand(horizon, action_dim, generator=torch.Generator().manual_seed(seed)) * 2 - 1)


def table(rows: list[dict]) -> str:
    """A markdown table of ``measure``'s rows (each with a ``defect`` and, optionally, a ``seed``)."""
    lines = ["| defect | seed | true change | flagged group's diagnosis (confidence) | top-1 | top-3 | "
             "change within 30% | systems: top-3 | flagged normals: no single cause |",
             "|---|---|---|---|---|---|---|---|---|"]
    yes = {True: "yes", False: "no", None: "-"}
    for r in rows:
        normals = f"{r['no_single_cause']} of {r['flagged_normal']}" if r["flagged_normal"] else "-"
        confidence = "" if r["confidence"] is None else f" ({r['confidence']:.2f})"
        systems = "-" if r["systems"] is None else f"{r['systems']:.2f}"
        lines.append(f"| {r['defect']} | {r.get('seed', '')} | {r['truth'] or '-'} | {r['group']}{confidence} | "
                     f"{yes[r['top1']]} | {yes[r['top3']]} | {yes[r['change']]} | {systems} | {normals} |")
    return "\n".join(lines)


def summary(rows: list[dict]) -> dict:
    """The shares over ``measure``'s rows (those measured against a truth): how often the group names
    the right cause, first and among three, and its change; each defective system's top 3; the
    flagged normal systems diagnosed "no single cause"."""
    all_rows, normals = rows, sum(r["flagged_normal"] for r in rows)
    rows = [r for r in rows if r["truth"] is not None]
    share = (lambda key: float(np.mean([r[key] for r in rows]))) if rows else (lambda key: None)  # noqa: E731
    return dict(defects=len(rows), group_top1=share("top1"), group_top3=share("top3"),
                change_within_30=share("change"), systems_top3=share("systems"), flagged_normals=normals,
                flagged_normals_no_single_cause=(sum(r["no_single_cause"] for r in all_rows) / normals
                                                 if normals else None))
