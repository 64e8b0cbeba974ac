"""Scoring candidate probes side by side: in this process, in local worker processes, or on Ray.

A probe search scores a generation's children independently, and each score is deterministic
(``SensitivityProxy`` re-seeds its fleet and detectors on every call), so where a score is computed
cannot change it: a ``ScorePool`` of any kind returns what a serial loop returns, in order.

- ``ScorePool(1)``: in this process, one candidate after another.
- ``ScorePool(n)``: ``n`` worker processes on this machine (``spawn``ed, each pinned to one CPU of
  this process's, so a worker's threaded MuJoCo fleet and torch use one core). A worker dies with
  the run that started it: it polls its parent every 0.1 s and exits once it is gone (a worker
  still starting checks as it starts), so a run killed at any instant (``kill -9`` included)
  leaves no process behind.
- ``ScorePool(address=...)``: Ray tasks of one CPU each, on the cluster at ``address`` (``"auto"``:
  the running one) or on a new local Ray instance (``"local"``). Ray ends a dead driver's tasks.

An objective is serialised once, with cloudpickle (``SensitivityProxy`` pickles as its arguments,
under a kilobyte, and rebuilds its fleet there); its bytes go with each local task (once into Ray's
object store), and each worker unpickles it once and keeps the objectives it has seen.
"""

from __future__ import annotations

import hashlib
import multiprocessing
import os
import threading
import time
from concurrent.futures import ProcessPoolExecutor
from typing import Callable, Sequence

import cloudpickle
import torch

from intersad.probes import OpenLoopSequence

_OBJECTIVES: dict[str, Callable] = {}  # a worker's objectives, by the hash of their bytes


def _score(token: str, blob: bytes, actions: torch.Tensor) -> float:
    """One candidate's score in a worker (the objective unpickled on first use)."""
    objective = _OBJECTIVES.get(token)
    if objective is None:
        objective = _OBJECTIVES[token] = cloudpickle.loads(blob)
    return float(objective(OpenLoopSequence(actions)))


def _watch(parent: int) -> None:
    while os.getppid() == parent:
        time.sleep(0.1)
    os._exit(1)  # the run is gone (killed or crashed): so is its worker, mid-score or not


def _start_worker(parent: int, cpus: list[int], counter) -> None:
    if os.getppid() != parent:  # the run died while this worker was starting
        os._exit(1)
    threading.Thread(target=_watch, args=(parent,), daemon=True).start()
    with counter.get_lock():
        index, counter.value = counter.value, counter.value + 1
    os.sched_setaffinity(0, {cpus[index % len(cpus)]})
    torch.set_num_threads(1)


class ScorePool:
    """Where a search's candidates are scored: ``score(objective, batch) -> [scores]``.

    Args:
        workers: local worker processes (1: in this process; ``None``: one per CPU this process may use).
        address: score on Ray instead: a cluster's address, ``"auto"``, or ``"local"`` (a new local
            instance of ``workers`` CPUs). Ray is started on first use and shut down by ``close``
            if this pool started it.
    """

    def __init__(self, workers: int | None = None, *, address: str | None = None):
        cpus = sorted(os.sched_getaffinity(0))
        workers = len(cpus) if workers is None else workers
        if not isinstance(workers, int) or isinstance(workers, bool) or workers < 1:
            raise ValueError(f"workers={workers!r} must be an int >= 1 (or null: one per CPU)")
        self.workers, self.address, self._cpus = workers, address, cpus
        self._executor = self._ray = None
        self._closed = False
        self._blobs: dict[int, tuple[Callable, str, object]] = {}  # id(objective) -> (objective, token, payload)
        self._lock = threading.Lock()  # searches of several seeds share one pool from their threads

    @property
    def parallel(self) -> bool:
        return self.address is not None or self.workers > 1

    def _payload(self, objective) -> tuple[str, object]:
        with self._lock:
            entry = self._blobs.get(id(objective))
            if entry is None:
                try:
                    blob = cloudpickle.dumps(objective)
                except Exception as e:
                    raise TypeError(f"objective {objective!r} cannot be sent to worker processes ({e}); "
                                    f"make it picklable or score in this process (workers=1)") from e
                token = hashlib.sha1(blob).hexdigest()
                if self.address is not None:
                    blob = self._ray_remote()[0].put(blob)  # once into the object store, not once a task
                # the objective kept alive, so that its id names it alone
                entry = self._blobs[id(objective)] = (objective, token, blob)
            return entry[1], entry[2]

    def _ray_remote(self):
        if self._ray is None:
            import ray

            started = not ray.is_initialized()
            if started:
                local = {"num_cpus": self.workers} if self.address == "local" else {}
                ray.init(address=self.address, include_dashboard=False, log_to_driver=False, configure_logging=False,
                         **local)
            self._ray = (ray, ray.remote(num_cpus=1)(_score), started)
        return self._ray

    def _pool(self) -> ProcessPoolExecutor:
        with self._lock:
            if self._closed:  # closed by another thread meanwhile: start nothing new
                raise RuntimeError("ScorePool.score: the pool is closed")
            if self._executor is None:
                context = multiprocessing.get_context("spawn")  # never fork a process with MuJoCo and torch threads
                self._executor = ProcessPoolExecutor(self.workers, mp_context=context, initializer=_start_worker,
                                                     initargs=(os.getpid(), self._cpus, context.Value("i", 0)))
            return self._executor

    def score(self, objective: Callable[[OpenLoopSequence], float], batch: Sequence[torch.Tensor]) -> list[float]:
        """``[objective(OpenLoopSequence(actions)) for actions in batch]``, computed where this pool scores."""
        if self._closed:
            raise RuntimeError("ScorePool.score: the pool is closed")
        if not self.parallel:
            return [float(objective(OpenLoopSequence(actions))) for actions in batch]
        token, payload = self._payload(objective)
        if self.address is not None:
            ray, remote, _ = self._ray_remote()
            return [float(s) for s in ray.get([remote.remote(token, payload, a) for a in batch])]
        pool = self._pool()
        return [f.result() for f in [pool.submit(_score, token, payload, a) for a in batch]]

    def close(self) -> None:
        """Stop scoring: pending candidates are dropped, running ones finish, the workers exit."""
        self._closed = True
        if self._executor is not None:
            self._executor.shutdown(wait=True, cancel_futures=True)
            self._executor = None
        if self._ray is not None:
            ray, _, started = self._ray
            if started:
                ray.shutdown()
            self._ray = None
        self._blobs.clear()

    def __enter__(self) -> "ScorePool":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
