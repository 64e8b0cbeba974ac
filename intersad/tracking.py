"""Experiment tracking: torchrl's ``WandbLogger`` (offline unless asked) or ``CSVLogger``.

Offline is the default because a training machine may not reach the wandb servers, and a run must
never wait on the network. ``mode="online"`` is the user's explicit choice.
"""

from __future__ import annotations

import os
import threading
import uuid
from pathlib import Path

from torchrl.record.loggers import CSVLogger as _TorchRLCSVLogger
from torchrl.record.loggers import WandbLogger
from torchrl.record.loggers.csv import CSVExperiment

BACKENDS = ("wandb", "csv", "none")
WANDB_MODES = ("offline", "online")


CSV_HEADER = "step,value\n"


class _HeadedCSVExperiment(CSVExperiment):
    """torchrl's CSV experiment with a ``step,value`` header on every scalar file (``pandas.read_csv``
    and spreadsheets read it as it is)."""

    def add_scalar(self, name: str, value: float, global_step: int | None = None):
        path = Path(self.log_dir) / "scalars" / f"{name}.csv"
        if str(path) not in self.files and (not path.is_file() or path.stat().st_size == 0):
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(CSV_HEADER)
        super().add_scalar(name, value, global_step)


class CSVLogger(_TorchRLCSVLogger):
    """torchrl's ``CSVLogger``, its files with a header."""

    def _create_experiment(self) -> CSVExperiment:
        return _HeadedCSVExperiment(str(Path(self.log_dir) / self.exp_name), video_format=self.video_format,
                                    video_fps=self.video_fps)


def make_logger(backend: str, run_dir: str | Path, exp_name: str, *, project: str = "intersad",
                mode: str = "offline", config: dict | None = None):
    """A torchrl logger writing under ``run_dir``, or ``None`` for ``backend="none"``."""
    if backend not in BACKENDS:
        raise ValueError(f"logger.backend={backend!r} is not one of {BACKENDS}")
    if backend == "none":
        return None
    run_dir = Path(run_dir)
    if backend == "csv":
        logger = CSVLogger(exp_name=exp_name, log_dir=str(run_dir / "logs"))
    else:
        if mode not in WANDB_MODES:
            raise ValueError(f"logger.mode={mode!r} is not one of {WANDB_MODES}")
        if mode == "offline":
            os.environ["WANDB_MODE"] = "offline"  # before wandb.init, so it never dials out
        logger = WandbLogger(
            exp_name=exp_name, offline=mode == "offline", save_dir=str(run_dir), project=project,
            log_env_packages=False, id=_wandb_id(run_dir),
        )
    if config is not None:
        logger.log_hparams(config)
    return logger


def metric_path(*parts) -> str:
    """A metric name from its parts, ``/`` between them and nowhere inside one: a method named
    "InterSAD-T w/o SEN" would split CSV folders and wandb panels at its slash."""
    return "/".join(str(part).replace("/", "-") for part in parts if part is not None and part != "")


def _wandb_id(run_dir: Path) -> str:
    """The run directory's wandb run id, made on its first run: a resumed run continues that wandb run."""
    path = run_dir / "wandb_id"
    if not path.exists():
        run_dir.mkdir(parents=True, exist_ok=True)
        path.write_text(uuid.uuid4().hex[:8])  # wandb's own ids are 8 characters of [a-z0-9]
    return path.read_text().strip()


class ThreadSafeLogger:
    """A logger whose calls from several threads (searches side by side) run one at a time."""

    def __init__(self, logger):
        self.logger, self._lock = logger, threading.Lock()

    def __getattr__(self, name):
        attr = getattr(self.logger, name)
        if not callable(attr):
            return attr

        def locked(*args, **kwargs):
            with self._lock:
                return attr(*args, **kwargs)

        return locked


def rewind(logger, prefix: str, step: int) -> None:
    """Forget what ``logger`` holds under ``prefix`` after ``step``: a resumed run logs those steps again.

    The CSV logger's files are cut back, so a resumed run's log reads as an uninterrupted one. A
    resumed wandb run continues the same run id (offline files are never edited): wandb keeps the
    steps it already has, which the resumed run reproduces, so there is nothing to cut.
    """
    if isinstance(logger, ThreadSafeLogger):
        logger = logger.logger
    if not isinstance(logger, CSVLogger):
        return
    root = Path(logger.experiment.log_dir) / "scalars" / prefix
    for path in root.rglob("*.csv") if root.is_dir() else ():
        lines = path.read_text().splitlines(keepends=True)
        kept = [line for line in lines if line == CSV_HEADER or int(line.split(",", 1)[0]) <= step]
        if len(kept) < len(lines):
            tmp = path.with_suffix(".tmp")
            tmp.write_text("".join(kept))
            tmp.replace(path)
