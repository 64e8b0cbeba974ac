"""What both recipes do around their components: the run directory, seeds, logger, resumable
training of each variant, cached baselines, and the final report.

A recipe builds components and hands them here; ``Run`` never builds a component itself, so a
user's recipe can swap any of them. One ``Run`` per process.
"""

from __future__ import annotations

import fcntl
import hashlib
import json
import logging
import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf

from intersad import config, report
from intersad.checkpoint import Checkpointer
from intersad.config import ConfigError, flatten
from intersad.probe_search import SearchResult, SearchSchedule, search_probe
from intersad.tracking import (
    ThreadSafeLogger,
    hydra_log_file,
    log_media,
    make_logger,
    metric_path,
    rewind,
    slug,
    tee_stdout,
)
from intersad.training import Member, TrainSchedule, train_population


@dataclass(frozen=True)
class Variant:
    """One trained model of the table: the full method or an ablation."""

    name: str
    sen: bool = True
    erm: bool = True


ABLATIONS = {"sen": "w/o SEN", "erm": "w/o ERM"}


def variants(method: str, ablations=("sen", "erm"), full_name: str | None = None) -> list[Variant]:
    """The full method (named ``full_name``, default ``method``), then one variant
    ``"{method} w/o X"`` without each component named in ``ablations``."""
    unknown = set(ablations) - set(ABLATIONS)
    if unknown:
        raise ValueError(f"baselines.ablations has unknown entries {sorted(unknown)}; known: {sorted(ABLATIONS)}")
    return [Variant(full_name or method)] + [
        Variant(f"{method} {ABLATIONS[a]}", sen=a != "sen", erm=a != "erm") for a in ablations
    ]


# Config keys of every recipe that cannot change what a method trains, so a resume may change them:
# where the run lives and what it prints, which baselines run, and the test protocol (`seed` and
# `train.seeds` pick training seeds, and each seed's checkpoints live apart). A recipe adds its own
# (``Run(resume_free=...)``); any other difference is refused.
RESUME_FREE = ("seed", "train.seeds", "run_dir", "progress", "torch_threads", "logger",
               "train.snapshot_every", "train.checkpoint_every", "train.log_every",
               "test.num_systems", "test.anomaly_ratio", "test.repeats", "test.seed", "test.detector",
               "baselines.random", "baselines.ablations", "baselines.detectors")
# (`env.defect` too, where no training fleet carries it: `training_view`.)


def training_view(config: dict) -> dict:
    """``config`` as training reads it: ``env.defect`` reaches a training fleet only through its anomalies
    (``train.anomaly_ratio`` > 0) or its manufacturing spread (``env.tolerance`` > 0), and never the
    search's proxy; otherwise it is the test fleets' alone, which a resume may change as it may
    ``test.defects``, and it reads as null here (so a run's signature is as with the default defect)."""
    env, train = config.get("env"), config.get("train")
    if (isinstance(env, dict) and env.get("defect") is not None and isinstance(train, dict)
            and train.get("anomaly_ratio") == 0 and not env.get("tolerance")):
        return {**config, "env": {**env, "defect": None}}
    return config


def _member_part(seed: int | None, candidate: int = 0) -> str:
    """A trained model's directory under its method: ``seed<S>``, then ``_candidate<C>`` past candidate 0."""
    return "_".join(([] if seed is None else [f"seed{seed}"]) + ([f"candidate{candidate}"] if candidate else []))


def config_changes(old: dict, new: dict, free=RESUME_FREE) -> list[str]:
    """``"key: old -> new"`` for every dotted key whose value differs, except keys under ``free``."""
    a, b = dict(flatten(old)), dict(flatten(new))
    unset = "<unset>"
    return [f"{k}: {a.get(k, unset)} -> {b.get(k, unset)}" for k in sorted(set(a) | set(b))
            if a.get(k, unset) != b.get(k, unset) and not any(k == f or k.startswith(f + ".") for f in free)]


def run_signature(config: dict, free=RESUME_FREE) -> str:
    """A hash of the settings a resume may not change (all but ``free``, read as ``training_view``, as
    ``Run._check_resume`` reads them): stored in every checkpoint file of a run, so that a file copied in
    from another run is refused."""
    kept = {k: v for k, v in flatten(training_view(config)) if not any(k == f or k.startswith(f + ".") for f in free)}
    return hashlib.sha1(json.dumps(kept, sort_keys=True, default=str).encode()).hexdigest()[:16]


def training_seeds(seeds, base: int = 0) -> list[int]:
    """``train.seeds``: a count ``k`` (the seeds ``base .. base + k - 1``) or an explicit list of seeds."""
    problem = config.seeds(seeds)
    if problem:
        raise ConfigError(f"train.seeds={seeds}: {problem}")
    return list(range(base, base + seeds)) if isinstance(seeds, int) else list(seeds)


def candidate_seed(seed: int, candidate: int) -> int:
    """The torch seed of a training seed's candidate ``candidate`` (``train.candidates``): the seed
    itself for candidate 0, so a run of one candidate is the plain run; else a draw of
    ``numpy.random.SeedSequence([seed, candidate])``, apart from any other seed's candidates."""
    if candidate == 0:
        return seed
    return int(np.random.SeedSequence([seed, candidate]).generate_state(1)[0])


_LOCKS: dict[Path, object] = {}  # run directory -> this process's open lock file


def lock_run_dir(directory: Path):
    """Hold ``directory/run.lock`` (``fcntl.flock``) for this process's life: a run of another process
    on the same directory is refused, naming the holder. The lock dies with its process, so a
    killed run's is taken over by the next run at once."""
    key = directory.resolve()
    if key in _LOCKS:  # this process's own, e.g. a recipe's main called twice
        return _LOCKS[key]
    handle = open(directory / "run.lock", "a+")
    try:
        fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        handle.seek(0)
        holder = handle.read().strip() or "another process"
        handle.close()
        raise ConfigError(f"run_dir={directory}: in use by {holder}; wait for it to end, or use another run_dir")
    handle.seek(0)
    handle.truncate()
    handle.write(f"process {os.getpid()} on {os.uname().nodename}\n")
    handle.flush()
    _LOCKS[key] = handle
    return handle


class Run:
    """The run directory and everything written to it.

    Args:
        cfg: the recipe's Hydra config (needs ``run_dir``, ``seed``, ``body``/``env`` naming the
            system kind, ``logger`` and ``train``).
        kind: the system kind checkpoints are tied to (``"cheetah"``, ``"virtualtaobao"``...).
        exp_name: the experiment's name for the logger.
        resume_free: the recipe's own keys a resume may change, beside ``RESUME_FREE``.
    """

    def __init__(self, cfg: DictConfig, kind: str, exp_name: str, resume_free: tuple[str, ...] = ()):
        self.cfg = cfg
        self.kind = kind
        self.dir = Path(cfg.run_dir)
        self.config = OmegaConf.to_container(cfg, resolve=True)
        self.free = RESUME_FREE + tuple(resume_free)
        self.signature = run_signature(self.config, self.free)
        self.dir.mkdir(parents=True, exist_ok=True)
        self._lock = lock_run_dir(self.dir)  # held until this process ends
        self._check_resume()
        torch.manual_seed(cfg.seed)
        # InterSAD's networks are small: one intra-op thread is fastest, and on a busy machine a
        # second thread that spins waiting for a core makes every LSTM call ~5x slower.
        torch.set_num_threads(cfg.torch_threads)
        # torchrl logs an INFO line for every replay buffer it fills (one per trained model); a run says
        # what it trains itself. RL_LOGGING_LEVEL, torchrl's own setting, still wins when given.
        if "RL_LOGGING_LEVEL" not in os.environ:
            logging.getLogger("torchrl").setLevel(logging.WARNING)
        self.logger = make_logger(
            cfg.logger.backend, self.dir, exp_name, project=cfg.logger.project, mode=cfg.logger.mode,
            config=self.config,
        )
        # what the run prints (its tables and lines, a recipe's own too) also goes to Hydra's run log,
        # <hydra.run.dir = run_dir>/<recipe>.log; the console's output is unchanged
        self.log_file = tee_stdout(hydra_log_file())
        self.progress = bool(cfg.progress)
        # train.seeds: a recipe seeds torch with each where it builds that seed's models, so they are
        # what a run of that seed alone builds
        self.seeds = training_seeds(cfg.train.seeds, base=cfg.seed)

    def _check_resume(self) -> None:
        """Refuse to resume methods trained under other settings (``RESUME_FREE`` and, where no training
        fleet reads it, ``env.defect`` aside: ``training_view``), listing each."""
        for path in sorted((self.dir / "checkpoints").glob("**/config.json")):
            changes = config_changes(training_view(json.loads(path.read_text())), training_view(self.config),
                                     self.free)
            if changes:
                method = path.parent.relative_to(self.dir / "checkpoints")
                raise ConfigError(f"run_dir={self.dir}: {method} was trained with other settings ("
                                  f"{'; '.join(changes)}); resume with those values or use a new run_dir")

    def checkpointer(self, name: str, seed: int | None = None, candidate: int = 0) -> Checkpointer:
        """The checkpoints of method ``name`` (and training seed, and candidate): the directory starts
        with the settings it is trained under (``config.json``), which a later resume must share."""
        directory = self._seed_dir(self.dir / "checkpoints", name, seed, candidate)
        if not (directory / "config.json").exists():
            report.write_json(directory / "config.json", self.config)
        return Checkpointer(directory, body=self.kind, config=self.config, signature=self.signature)

    @staticmethod
    def _seed_dir(base: Path, name: str, seed: int | None, candidate: int = 0) -> Path:
        return base / slug(name) / _member_part(seed, candidate)

    def replay_storage(self, variant: Variant, seed: int | None = None, candidate: int = 0) -> Path:
        """On-disk storage of a variant's replay buffer: under ``replay.scratch_dir`` if given, else the run."""
        base = Path(self.cfg.replay.scratch_dir) if self.cfg.replay.scratch_dir else self.dir / "replay"
        return self._seed_dir(base, variant.name, seed, candidate) / "storage"

    def _schedule(self) -> TrainSchedule:
        t = self.cfg.train
        return TrainSchedule(
            iterations=t.iterations, warmup=t.warmup, lr_model=t.lr_model, lr_policy=t.lr_policy,
            grad_clip=t.grad_clip, checkpoint_every=t.checkpoint_every, log_every=t.log_every,
            select_every=t.select_every, snapshot_every=t.snapshot_every,
        )

    def _member(self, variant: Variant, seed: int | None, *, env, policy, model_loss, sen_loss, buffer,
                on_first_batch=None, select=None, selected=None, candidate: int = 0) -> Member:
        return Member(env=env, policy=policy, model_loss=model_loss, sen_loss=sen_loss if variant.sen else None,
                      buffer=buffer if variant.erm else None,
                      checkpointer=self.checkpointer(variant.name, seed, candidate),
                      name=metric_path(variant.name, _member_part(seed, candidate)),
                      on_first_batch=on_first_batch, select=select, selected=selected)

    def train(self, variant: Variant, *, env, policy, model_loss, sen_loss, buffer, seed: int | None = None,
              candidate: int = 0, on_first_batch=None, select=None, selected=None) -> dict:
        """Train one variant, resuming from its checkpoint in this run directory if there is one.

        ``on_first_batch(batch)`` runs once on a fresh run's first collected batch (e.g. fitting
        the encoder's observation normaliser); ``select(policy)`` (or several, with ``selected``) is
        ``training.train``'s label-free policy selection, every ``train.select_every`` iterations. ``seed`` (and
        ``candidate``, for a seed trained several times) keeps each model's checkpoint apart."""
        m = self._member(variant, seed, env=env, policy=policy, model_loss=model_loss, sen_loss=sen_loss,
                         buffer=buffer, on_first_batch=on_first_batch, select=select, selected=selected,
                         candidate=candidate)
        return train_population([m], schedule=self._schedule(), logger=self.logger, progress=self.progress)[0]

    def train_population(self, variant: Variant, members: dict[int, dict]) -> None:
        """Train one variant for several seeds at once, ``{seed: train's keyword arguments}``, as one
        population (``training.train_population``). Its checkpoint lives beside the seeds' own, named
        by its seeds; once every seed's own checkpoint is written it goes. A seed with a checkpoint of
        its own is loaded if it is done, else resumed alone (it was started alone)."""
        members = {seed: self._member(variant, seed, **kw) for seed, kw in members.items()}

        def population(seeds):
            directory = self._seed_dir(self.dir / "checkpoints", variant.name, None)
            return Checkpointer(directory / f"population_seeds{'-'.join(map(str, seeds))}", body=self.kind,
                                config=self.config, signature=self.signature)

        if not population(members).exists():  # an interrupted population resumes whole
            for seed, m in list(members.items()):
                if m.checkpointer.exists():  # done: loaded; started alone (train.population=false): resumed alone
                    train_population([m], schedule=self._schedule(), logger=self.logger, progress=self.progress)
                    del members[seed]
        if members:
            checkpointer = population(members) if len(members) > 1 else None
            train_population(list(members.values()), schedule=self._schedule(), checkpointer=checkpointer,
                             logger=self.logger, progress=self.progress)

    def search(self, name: str, *, objective, horizon: int, action_dim: int, seed: int | None = None,
               validators=(), pool=None, position: int | None = None, reader=None) -> SearchResult:
        """Search a probe for ``objective`` (``probe_search.search_probe`` with ``cfg.search``),
        resuming from this run directory; the probe found is also written as the method's
        checkpoint, so ``recipes/score.py`` scores it like a trained policy. ``pool``: where its
        candidates are scored (``intersad.workers.ScorePool``; default: in this process).
        ``reader``: ``probe -> detector name``, the detector chosen for the probe found in place of
        the search's own (written in the checkpoint alike)."""
        checkpointer = self.checkpointer(name, seed)
        result = search_probe(
            objective, horizon, action_dim, schedule=SearchSchedule(**OmegaConf.to_container(self.cfg.search)),
            validators=validators, seed=self.cfg.seed if seed is None else seed,
            checkpoint=checkpointer.directory / "search.pt",
            logger=self.logger, name=metric_path(name, None if seed is None else f"seed{seed}"), progress=self.progress,
            pool=pool, position=position, signature=self.signature,
        )
        if reader is not None:
            result = replace(result, detector=reader(result.probe))
        checkpointer.save(iteration=len(result.history) - 1, modules={"policy": result.probe}, optimizers={}, done=True,
                          extra={"sensitivity": result.score, "history": result.history, "detector": result.detector})
        return result

    def searches(self, name: str, objectives: dict[int, tuple], *, horizon: int, action_dim: int,
                 pool, readers: dict | None = None) -> dict[int, SearchResult]:
        """``search`` for every training seed, ``{seed: (objective, validators)}``, side by side: each
        seed's search in a thread of its own, all of them scoring on ``pool``'s workers (a pool
        that scores in this process runs them one after another). Each seed's result is what its
        search alone gives. ``readers``: ``{seed: reader}``, each seed's ``search(reader=...)``."""
        def one(position, seed):
            objective, validators = objectives[seed]
            return seed, self.search(name, objective=objective, horizon=horizon, action_dim=action_dim, seed=seed,
                                     validators=validators, pool=pool, position=position,
                                     reader=(readers or {}).get(seed))

        if not pool.parallel or len(objectives) == 1:
            return dict(one(None, seed) for seed in objectives)
        logger = self.logger
        self.logger = None if logger is None else ThreadSafeLogger(logger)  # the seeds log from their own threads
        threads = ThreadPoolExecutor(len(objectives))
        try:
            return dict(threads.map(one, range(len(objectives)), list(objectives)))
        except BaseException:  # Ctrl-C or a seed's error: the other searches stop at their next score
            pool.close()
            raise
        finally:
            threads.shutdown(wait=True)
            self.logger = logger

    def report(self, sections: list[tuple[dict, dict]], payload: dict, title: str, embed: tuple = ()) -> dict:
        """Write ``results.json``, print the tables, plot ROC curves and the first section's embedding,
        and with several sections ``summary.png`` (``report.plot_summary``); a wandb logger gets the
        figures as ``wandb.Image`` and the tables as one ``wandb.Table``.

        Args:
            sections: ``(tags, results)`` pairs: ``tags`` labels a setting (``{}`` for InterSAD-T,
                ``{"fake_click_ratio": a}`` for InterSAD-R), ``results`` is ``evaluate``'s output.
            payload: the JSON layout without ``config`` (filled in here).
            embed: methods whose first-repeat features are drawn as a 2-D PCA scatter.
        """
        payload = {**payload, "config": self.config}
        report.write_json(self.dir / "results.json", payload)
        figures = {}
        # file names from each defect's name, never its repr (a "/" or braces in it would break the path)
        for (tags, results), suffix in zip(sections, report.file_suffixes([t for t, _ in sections])):
            heading = title + "".join(f", {k}={v}" for k, v in tags.items())
            summaries = {name: r["summary"] for name, r in results.items()}
            print("\n" + report.markdown_table(summaries, heading))
            for name, r in results.items():  # diverged systems are ranked first; say which they were
                if any(r.get("unstable", ())):
                    print(f"{name}: {sum(map(len, r['unstable']))} systems went unstable while probed over "
                          f"{len(r['unstable'])} test fleets (ranked most anomalous); in the first fleet: "
                          f"{r['unstable'][0][:20]}")
            report.plot_roc(results, self.dir / f"roc{suffix}.png", heading)
            figures[f"roc{suffix}"] = self.dir / f"roc{suffix}.png"
            for name in embed:
                r = results[name]
                report.plot_embedding(r["features"], r["labels"], self.dir / f"pca_{slug(name)}{suffix}.png",
                                      f"{name}: features of the first test fleet{heading[len(title):]}")
            if self.logger is not None:
                rewind(self.logger, metric_path(f"eval{suffix}"), -1)  # a rerun of a finished run logs its table once
                for name, s in summaries.items():
                    for key, value in s.items():
                        self.logger.log_scalar(metric_path(f"eval{suffix}", name, key), value, step=0)
        if len(sections) > 1:  # several settings (anomaly strengths, defects, noise levels): one figure of all
            report.plot_summary(sections, self.dir / "summary.png", title)
            figures["summary"] = self.dir / "summary.png"
        log_media(self.logger, figures, {"results": report.results_table(sections)})  # wandb only
        print(f"\nresults: {self.dir / 'results.json'}")
        return payload

