"""Sensitivity-guided probe search: how InterSAD-T chooses its probe.

The paper's loop moves a policy by System Embedding Neutralization (SEN) alone: it makes normal
systems respond alike, and a probe that makes *every* system respond alike, defective or not, is
one of its minima; which probe training ends on depends on the seed (see docs/results.md).
This module searches the probe for the quantity detection needs, the label-free
``intersad.sensitivity.SensitivityProxy``: how well a detector separates randomly perturbed bodies
from nominal ones under the probe. That score rewards neutralisation (a small normal spread) and
sensitivity (perturbed bodies moved out of it) together.

The search is a (mu + lambda) evolution strategy over open-loop action sequences ``[T, action_dim]``
in the action box: ``initial`` uniform random sequences are scored, then each generation mutates
the ``elites`` best so far (``population`` children, the parents in turn, Gaussian steps of
``mutation_std`` clipped to the box). Children of the best sequences, rather than samples of a
Gaussian fitted to them: the average of good probes is a weaker probe (it excites the body less).
The best sequence found is the probe; the best of the initial random ones is the ``RS-selected``
baseline (random probing with the same label-free choice, no search). With validators (fresh
proxies), "best" is judged again at the end: the finalists are re-scored on them, so that the
probe is one whose score holds on other random defects, not the luckiest of hundreds of draws.
Every generation is checkpointed: an interrupted search resumes exactly.

It must not read a test fleet: the objective's only labels are the perturbations it drew itself.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

import torch
from tqdm import tqdm

from intersad.checkpoint import atomic_save, load_data
from intersad.config import ConfigError, integer, number
from intersad.probes import OpenLoopSequence
from intersad.tracking import rewind
from intersad.workers import ScorePool


@dataclass
class SearchSchedule:
    """How long the probe search runs.

    Attributes:
        initial: uniform random sequences scored first (their best is ``RS-selected``).
        generations: generations of the evolution strategy after them.
        population: sequences sampled per generation.
        elites: best sequences so far that are mutated.
        mutation_std: std of a mutation's Gaussian step per action coordinate (the box is [-1, 1]).
        finalists: with validators, the best sequences (of all, and of the initial draw for
            RS-selected) re-scored on them at the end; 0: keep the best score as it is.
    """

    initial: int = 24
    generations: int = 20
    population: int = 12
    elites: int = 4
    mutation_std: float = 0.2
    finalists: int = 8

    def __post_init__(self):
        # the recipes' config rules of search.* are these (intersad.config.schedule_check): messages
        # name the key as typed on the command line
        rules = {name: integer(min=0 if name in ("generations", "finalists") else 1)
                 for name in ("initial", "generations", "population", "elites", "finalists")}
        for name, rule in {**rules, "mutation_std": number(min=0, open_min=True)}.items():
            problem = rule(getattr(self, name))
            if problem:
                raise ConfigError(f"search.{name}={getattr(self, name)}: {problem}")
        if self.elites > self.initial:  # the elites are drawn from the initial sequences first
            raise ConfigError(f"search.elites={self.elites}: must be <= search.initial={self.initial}")


@dataclass
class SearchResult:
    probe: OpenLoopSequence  # the best sequence found
    score: float  # its objective score (with validators: the mean of that and its validators' scores)
    rs_selected: OpenLoopSequence  # the best of the initial random sequences
    rs_selected_score: float
    history: list[float]  # the best score after the initial draw and after each generation
    detector: str | None = None  # the detector that reads ``probe`` best, where the objective chooses one


def search_probe(
    objective: Callable[[OpenLoopSequence], float],
    horizon: int,
    action_dim: int,
    *,
    schedule: SearchSchedule = SearchSchedule(),
    validators: Sequence[Callable[[OpenLoopSequence], float]] = (),
    seed: int = 0,
    checkpoint: str | os.PathLike | None = None,
    logger=None,
    name: str = "search",
    progress: bool = True,
    pool: ScorePool | None = None,
    position: int | None = None,
    signature: str | None = None,
) -> SearchResult:
    """Search an open-loop probe maximising ``objective`` (e.g. a ``SensitivityProxy``).

    ``validators``: objectives of the same kind drawn independently (fresh ``SensitivityProxy``
    seeds: other random defects, placements, initial states and noise). The best of hundreds of
    noisy scores is mostly a lucky one, so the ``schedule.finalists`` best sequences are re-scored
    on them and the probe is the finalist of the best mean score (objective's and validators');
    RS-selected likewise among the initial draw's finalists. Nothing of this is checkpointed: it is
    recomputed from the search's candidates, deterministically.

    ``checkpoint``: a file the search state is written to after every generation and resumed from
    (candidates, scores, random state); a finished search returns from it without scoring again.
    An objective with a ``best_detector(probe) -> (name, score)`` method (``SensitivityProxy``) also
    names the detector that reads the probe found best (``SearchResult.detector``).

    ``pool``: where candidates are scored (``intersad.workers.ScorePool``: a generation's children,
    and the finalists on each validator, side by side; default: in this process); the result does
    not depend on it. ``position``: the progress bar's line, for searches run side by side.
    ``signature``: the run's (``intersad.run.run_signature``), stored in the checkpoint; a resume
    refuses a checkpoint of another run.
    """
    pool = ScorePool(1) if pool is None else pool
    shape = (int(horizon), int(action_dim))
    generator = torch.Generator().manual_seed(int(seed))
    candidates, scores, generation = torch.empty(0, *shape), torch.empty(0, dtype=torch.float64), -1
    path = None if checkpoint is None else Path(checkpoint)
    # what a resumed search must share with the one that wrote the checkpoint (it may run longer)
    settings = {"initial": schedule.initial, "population": schedule.population, "elites": schedule.elites,
                "mutation_std": float(schedule.mutation_std), "seed": int(seed)}
    if path is not None and path.exists():
        candidates, scores, generation, rng = _resumed(path, shape, settings, signature)
        generator.set_state(rng)
        rewind(logger, name, generation)  # what a killed run logged past its checkpoint

    def save():
        if path is not None:
            atomic_save({"candidates": candidates, "scores": scores, "generation": generation,
                         "rng": generator.get_state(), "settings": settings, "signature": signature}, path)

    total = schedule.initial + schedule.generations * schedule.population
    bar = tqdm(total=total, initial=len(scores), desc=name, disable=not progress, dynamic_ncols=True,
               position=position)

    def score_all(batch: torch.Tensor) -> torch.Tensor:
        out = pool.score(objective, list(batch))
        bar.update(len(out))
        bar.set_postfix(best=f"{max(out + scores.tolist()):.4f}")
        return torch.tensor(out, dtype=torch.float64)

    try:
        if generation < 0:  # the initial uniform random draw
            candidates = torch.rand(schedule.initial, *shape, generator=generator) * 2 - 1
            scores, generation = score_all(candidates), 0
            _log(logger, name, scores, generation)  # before the save: a resume rewinds the log to it
            save()
        while generation < schedule.generations:
            new = _children(candidates, scores, schedule, generator)
            candidates, scores = torch.cat([candidates, new]), torch.cat([scores, score_all(new)])
            generation += 1
            _log(logger, name, scores, generation)
            save()
    finally:
        bar.close()
    return _result(objective, candidates, scores, generation, schedule, validators, progress, name, pool, position)


def _children(candidates: torch.Tensor, scores: torch.Tensor, schedule: SearchSchedule,
              generator: torch.Generator) -> torch.Tensor:
    """A generation: ``schedule.population`` mutants of the elites (the best ``schedule.elites`` so far,
    each parent in turn), Gaussian steps of ``schedule.mutation_std``, clamped to the action bounds."""
    elites = candidates[scores.argsort(descending=True, stable=True)[: schedule.elites]]
    parents = elites[torch.arange(schedule.population) % schedule.elites]
    step = schedule.mutation_std * torch.randn(schedule.population, *candidates.shape[1:], generator=generator)
    return (parents + step).clamp(-1.0, 1.0)


def _result(objective, candidates, scores, generation, schedule: SearchSchedule, validators, progress: bool,
            name: str, pool: ScorePool, position: int | None) -> SearchResult:
    """The search's outcome after ``generation`` generations: its best probe and RS-selected's (among
    finalists re-scored on the validators, if any), the history of best scores, the detector chosen."""
    # a checkpoint of a longer search answers for the generations asked here
    generation = min(generation, schedule.generations)
    n = schedule.initial + generation * schedule.population
    candidates, scores = candidates[:n], scores[:n]
    initial = scores[: schedule.initial]
    history = [float(initial.max())] + [float(scores[: schedule.initial + g * schedule.population].max())
                                        for g in range(1, generation + 1)]
    best, rs_best = int(scores.argmax()), int(initial.argmax())
    if validators and schedule.finalists:
        best, rs_best, scores = _validate(candidates, scores, schedule, validators, progress, name, pool, position)
    probe = OpenLoopSequence(candidates[best])
    detector = objective.best_detector(probe)[0] if hasattr(objective, "best_detector") else None
    return SearchResult(probe, float(scores[best]), OpenLoopSequence(candidates[rs_best]), float(scores[rs_best]),
                        history, detector)


def _resumed(path: Path, shape: tuple, settings: dict, signature: str | None):
    """A search checkpoint's ``(candidates, scores, generation, rng state)``, refused if it is not one,
    is another run's, or was written for other probes or settings."""
    state = load_data(path, "delete it to search again")
    if not isinstance(state, dict) or "candidates" not in state:
        raise ConfigError(f"{path}: not a search checkpoint; delete it to search again")
    if signature is not None and state.get("signature") != signature:
        raise ConfigError(f"{path}: a search checkpoint of another run (run signature {state.get('signature')}, "
                          f"this run's {signature}): it was copied in from elsewhere; delete it to search again")
    if tuple(state["candidates"].shape[1:]) != shape:
        raise ConfigError(f"search checkpoint {path} holds probes of shape {tuple(state['candidates'].shape[1:])}, "
                         f"this run searches {shape}")
    changed = {k: (v, settings[k]) for k, v in state.get("settings", {}).items() if v != settings[k]}
    if changed:
        raise ConfigError(f"search checkpoint {path} was written with other settings "
                         f"{', '.join(f'search.{k}={a} (now {b})' for k, (a, b) in changed.items())}: "
                         f"resume with those, or start in a new run directory")
    return state["candidates"], state["scores"], int(state["generation"]), state["rng"]


def _validate(candidates, scores, schedule: SearchSchedule, validators, progress: bool, name: str,
              pool: ScorePool, position: int | None):
    """The finalists' mean scores over the objective and every validator: ``(best, rs_best, scores)``,
    ``scores`` holding those means for the finalists (the other candidates keep their own)."""
    k = schedule.finalists
    order = scores.argsort(descending=True, stable=True)
    rs_order = scores[: schedule.initial].argsort(descending=True, stable=True)
    finalists = sorted({int(i) for i in order[:k]} | {int(i) for i in rs_order[:k]})
    means = scores.clone()
    total = scores[finalists].clone()
    with tqdm(total=len(finalists) * len(validators), desc=f"{name} finalists", disable=not progress,
              dynamic_ncols=True, position=position) as bar:
        for validator in validators:
            total += torch.tensor(pool.score(validator, list(candidates[finalists])), dtype=torch.float64)
            bar.update(len(finalists))
    means[finalists] = total / (1 + len(validators))
    best = max((int(i) for i in order[:k]), key=lambda i: (float(means[i]), -i))
    rs_best = max((int(i) for i in rs_order[:k]), key=lambda i: (float(means[i]), -i))
    return best, rs_best, means


def _log(logger, name: str, scores: torch.Tensor, generation: int) -> None:
    if logger is not None:
        logger.log_scalar(f"{name}/sensitivity_best", float(scores.max()), step=generation)
