"""Sweeps: many recipe runs, each in its own run directory, run as Ray tasks.

A ``Task`` is a recipe command line and the run directory it writes; it is done once its
``results.json`` is there (a recipe writes it last). ``run_sweep`` runs every task not done yet as
a Ray task, a subprocess running the recipe with its output in ``<run_dir>.log``, on a local Ray
instance (one task per core) or on the cluster at ``address`` (whose nodes must see the run
directories, e.g. on a shared file system), under one progress bar over the tasks. A task that
fails or is killed leaves its run directory as it was: the next call runs it again, alone, and the
recipe resumes from its checkpoints, so a sweep ends with the results of an uninterrupted one.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

from tqdm import tqdm


@dataclass(frozen=True)
class Task:
    """One recipe run: ``python RECIPE ARGS... run_dir=RUN_DIR``."""

    name: str
    recipe: str
    args: tuple[str, ...]
    run_dir: Path

    @property
    def done(self) -> bool:
        return (self.run_dir / "results.json").is_file()

    def results(self) -> dict:
        return json.loads((self.run_dir / "results.json").read_text())

    def command(self) -> list[str]:
        return [sys.executable, self.recipe, *self.args, f"run_dir={self.run_dir}"]


def _run(command: list[str], log: str) -> int:
    Path(log).parent.mkdir(parents=True, exist_ok=True)
    with open(log, "a") as out:
        return subprocess.run(command, stdout=out, stderr=subprocess.STDOUT).returncode


def run_sweep(tasks: list[Task], *, address: str | None = None, num_cpus: int | None = None,
              progress: bool = True) -> dict[str, int]:
    """Run the tasks not done yet as Ray tasks; returns ``{name: exit status}`` of those it ran."""
    names = [t.name for t in tasks]
    if len(set(names)) != len(names):
        raise ValueError(f"task names must be unique, got {names}")
    todo = [t for t in tasks if not t.done]
    if not todo:
        return {}
    import ray

    started = not ray.is_initialized()
    if started:
        local = {} if address else {"num_cpus": num_cpus or len(os.sched_getaffinity(0))}
        ray.init(address=address, include_dashboard=False, log_to_driver=False, configure_logging=False, **local)
    remote = ray.remote(num_cpus=1)(_run)
    pending = {remote.remote(t.command(), str(t.run_dir) + ".log"): t for t in todo}
    codes: dict[str, int] = {}
    bar = tqdm(total=len(tasks), initial=len(tasks) - len(todo), desc="sweep", unit="task", disable=not progress,
               dynamic_ncols=True)
    try:
        while pending:
            (ready,), _ = ray.wait(list(pending), num_returns=1)
            task = pending.pop(ready)
            codes[task.name] = ray.get(ready)
            bar.update(1)
            bar.set_postfix(last=task.name, failed=sum(c != 0 for c in codes.values()))
    finally:
        bar.close()
        if started:
            ray.shutdown()
    return codes
