"""The test protocol: probe a fresh test fleet, score every system, compare with the hidden labels.

Each repeat builds a new test fleet (new defect placement, initial states and observation noise),
probes it with every method's policy from the same seed (so all methods see the same systems,
initial states and noise draws), scores a feature with a detector, and records ROC-AUC, average
precision and precision@n. Labels are read here, and only here.

It must not train anything: trained policies and encoders come in, numbers go out.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from typing import Callable

import numpy as np
import torch
from tensordict import TensorDictBase
from torchrl.envs.utils import ExplorationType, set_exploration_type
from tqdm import tqdm

from intersad import keys
from intersad.detectors import seeded
from intersad.features import features
from intersad.metrics import detection_metrics, summarize
from intersad.probes import PerSystemRandom, SharedRandomSequence


@dataclass
class Method:
    """One row of the results table: probe with ``probe``, score ``feature`` with ``detector``.

    Attributes:
        name: the row's name (``"InterSAD-T"``, ``"RS-iForest"``...).
        probe: a policy module, or a callable ``repeat -> policy`` for probes that change per
            repeat (a new random sequence each time).
        detector: an unfitted detector (``intersad/detectors.py``); each repeat fits a copy seeded
            with the repeat's seed.
        feature: ``"state"``, ``"trajectory"``, ``"embedding"`` or ``"reward"``.
        encoder: the encoder for ``feature="embedding"``.
        scorer: instead of probe + detector, a callable ``(fleet, seed) -> scores [N]`` for methods
            that choose their own probes (RRA).
        supplementary: reported beside the main table (``results.json["supplementary"]``).
        seed: the training seed of a trained probe (``None`` for untrained ones). Rows of one
            ``name`` and several seeds are one method: its summary pools every seed's repeats.
    """

    name: str
    probe: object
    detector: object = None
    feature: str = "state"
    encoder: object = None
    scorer: Callable | None = None
    supplementary: bool = False
    seed: int | None = None

    @property
    def key(self) -> str:
        """The name of this (method, seed) pair in ``evaluate``'s per-seed results."""
        return self.name if self.seed is None else f"{self.name} [seed {self.seed}]"

    def __post_init__(self):
        if self.detector is None and self.scorer is None:
            raise ValueError(f"method {self.name!r}: give a detector (or a scorer that scores systems itself)")

    def policy(self, repeat: int):
        if isinstance(self.probe, torch.nn.Module):
            return self.probe
        return self.probe(repeat)


@torch.no_grad()
def probe(fleet, policy) -> TensorDictBase:
    """Probe every slot of ``fleet`` once for its horizon with the deterministic ``policy``: ``[B, T]``."""
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        td = fleet.rollout(fleet.horizon, policy, break_when_any_done=False)
    unstable = td["next", keys.UNSTABLE][:, -1]
    if unstable.any():
        warnings.warn(
            f"{int(unstable.sum())} systems went unstable while probed (indices "
            f"{td[keys.SYSTEM_INDEX][unstable, 0].tolist()[:10]}...); they are scored from their frozen state"
        )
    return td


@torch.no_grad()
def response_spread(fleet, policy, scale: torch.Tensor | None = None, seed: int = 0) -> float:
    """How differently the systems of ``fleet`` respond to ``policy``: the across-system variance
    of the observed states, per state coordinate divided by ``scale`` and averaged over time.

    Label-free: on a fleet of normal systems it measures what SEN means to minimise, in state
    space rather than through the encoder, so it can select among a training run's policies.
    Re-seeds ``fleet`` so that every call compares policies on the same initial states and noise.
    """
    fleet.set_seed(seed)
    obs = probe(fleet, policy)[keys.OBS]
    if scale is not None:
        obs = obs / scale
    return obs.var(0, unbiased=False).mean().item()


def unstable_systems(td: TensorDictBase) -> np.ndarray:
    """``[N]`` bool: the systems whose simulation diverged at any step of the probe (none for
    systems that cannot diverge, whose trajectories carry no such flag)."""
    flag = td.get((keys.NEXT, *keys.UNSTABLE), None)
    if flag is None:
        return np.zeros(td.shape[0], dtype=bool)
    return flag.reshape(td.shape[0], -1).any(-1).numpy()


def unstable_first(scores: np.ndarray, unstable: np.ndarray) -> np.ndarray:
    """``scores`` with every unstable system moved above every stable one, in their own score order.

    A system that diverges under a probe is the most anomalous there is, whatever its frozen
    state looks like to a detector."""
    scores = np.asarray(scores, dtype=np.float64)
    if not unstable.any() or unstable.all():
        return scores
    lift = scores[~unstable].max() - scores[unstable].min() + 1.0
    return np.where(unstable, scores + lift, scores)


def score(td: TensorDictBase, method: Method, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """The method's feature matrix ``[N, F]`` and its anomaly scores ``[N]`` (higher = more abnormal;
    systems that went unstable while probed rank above all others, see ``unstable_first``)."""
    detector = seeded(method.detector, seed)
    x = features(td, kind=method.feature, encoder=method.encoder)
    return x, unstable_first(detector.fit(x).decision_scores_, unstable_systems(td))


def evaluate(
    methods: list[Method],
    make_test_fleet: Callable[[int], object],
    *,
    repeats: int = 5,
    seed: int = 0,
    progress: bool = True,
) -> dict:
    """Run every method on ``repeats`` fresh test fleets.

    Args:
        methods: the table's rows.
        make_test_fleet: ``seed -> fleet`` with all its systems in one probing batch.
        repeats: independent test fleets (the paper: 10 for -T, 5 for -R).
        seed: base seed; repeat ``r`` uses ``seed + r``.

    Returns: ``{name: {"summary": {roc_auc_mean, ...}, "repeats": [...], "unstable": [...], and
    the first repeat's "scores", "labels" and "features"}}``; ``"unstable"`` lists, per repeat, the
    indices of the systems that diverged under the method's probe (ranked first by ``score``). A
    method trained with several seeds has one entry: its summary pools the repeats of every seed,
    ``"per_seed"`` lists each seed's summary and its first seed's scores are the ones kept.
    """
    if repeats < 1:
        raise ValueError(f"repeats must be >= 1, got {repeats}")
    names = [m.key for m in methods]
    if len(set(names)) != len(names):
        raise ValueError(f"method names must be unique (per training seed), got {names}")
    results = {m.key: {"repeats": [], "unstable": []} for m in methods}
    bar = tqdm(total=repeats * len(methods), desc="evaluate", disable=not progress, dynamic_ncols=True)
    for r in range(repeats):
        fleet = make_test_fleet(seed + r)
        for m in methods:
            fleet.set_seed(seed + r)  # every method meets the same initial states and noise draws
            if m.scorer is not None:
                labels, x, scores = fleet.labels.numpy(), None, np.asarray(m.scorer(fleet, seed + r))
                unstable = []
            else:
                td = probe(fleet, m.policy(r))
                labels = td[keys.LABEL][:, 0].numpy()
                x, scores = score(td, m, seed + r)
                unstable = td[keys.SYSTEM_INDEX][unstable_systems(td), 0].tolist()
            results[m.key]["repeats"].append(detection_metrics(labels, scores))
            results[m.key]["unstable"].append(unstable)
            if r == 0:
                results[m.key].update(scores=scores, labels=labels, features=x)
            bar.update(1)
            bar.set_postfix(repeat=r, method=m.key, auc=f"{results[m.key]['repeats'][-1]['roc_auc']:.3f}")
    bar.close()
    for m in methods:
        results[m.key]["summary"] = summarize(results[m.key]["repeats"])
    return _pool_seeds(results, methods)


def _pool_seeds(results: dict, methods: list[Method]) -> dict:
    """One entry per method name; a method with training seeds pools their repeats."""
    pooled = {}
    for m in methods:
        r = results[m.key]
        if m.seed is None:
            pooled[m.name] = r
            continue
        entry = pooled.setdefault(m.name, {**r, "repeats": [], "unstable": [], "per_seed": []})
        entry["repeats"] += r["repeats"]
        entry["unstable"] += r["unstable"]
        entry["per_seed"].append({"seed": m.seed, **{f"{k}_mean": r["summary"][f"{k}_mean"]
                                                     for k in ("roc_auc", "ap", "precision_at_n")}})
    for entry in pooled.values():
        if "per_seed" in entry:
            entry["summary"] = summarize(entry["repeats"])
            entry["summary"]["roc_auc_seed_min"] = min(s["roc_auc_mean"] for s in entry["per_seed"])
    return pooled


def random_probing(prefix: str, horizon: int, action_dim: int, feature: str, detectors: dict) -> list[Method]:
    """The random-probing baselines ``{prefix}-{label}``, one per ``label: detector`` of ``detectors``.

    Main rows: the paper's protocol, one uniform random sequence per repeat shared open loop by all
    systems. Supplementary rows ``(per-system)``: independent random actions for every system.
    """
    methods = []
    for label, detector in detectors.items():
        methods.append(Method(f"{prefix}-{label}", lambda r: SharedRandomSequence(horizon, action_dim, seed=r),
                              detector, feature))
        methods.append(Method(f"{prefix}-{label} (per-system)", lambda r: PerSystemRandom(action_dim, seed=r),
                              detector, feature, supplementary=True))
    return methods


def tables(results: dict, methods: list[Method]) -> dict:
    """``{"methods": {name: summary}, "supplementary": {...}}`` for ``results.json``; each summary
    has ``unstable``, the number of systems that diverged under the method's probes, all repeats."""
    extra = {m.name for m in methods if m.supplementary}
    out = {"methods": {}, "supplementary": {}}
    for name, r in results.items():
        entry = {k: float(v) for k, v in r["summary"].items()}
        entry["unstable"] = sum(len(u) for u in r["unstable"])
        if "per_seed" in r:
            entry["per_seed"] = [{k: (int(v) if k == "seed" else float(v)) for k, v in s.items()}
                                 for s in r["per_seed"]]
        out["supplementary" if name in extra else "methods"][name] = entry
    return out
