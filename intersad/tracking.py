"""Experiment tracking: torchrl's ``WandbLogger`` (offline unless asked) or ``CSVLogger``.

Offline is the default because a training machine may not reach the wandb servers, and a run must
never wait on the network. ``mode="online"`` is the user's explicit choice.
"""

from __future__ import annotations

import logging
import os
import re
import sys
import threading
import uuid
from pathlib import Path

from torchrl.record.loggers import CSVLogger as _TorchRLCSVLogger
from torchrl.record.loggers import WandbLogger as _TorchRLWandbLogger
from torchrl.record.loggers.csv import CSVExperiment

BACKENDS = ("wandb", "csv", "none")
WANDB_MODES = ("offline", "online")


CSV_HEADER = "step,value\n"


def slug(name: str) -> str:
    """``name`` as one path-safe part, lower case, runs of anything but ``a-z0-9`` as one ``_``:
    "InterSAD-T (paper loop)" -> ``intersad_t_paper_loop`` (a method's checkpoint folder, and its
    metrics' folder and wandb panel)."""
    return re.sub(r"[^a-z0-9]+", "_", str(name).lower()).strip("_")


def metric_path(*parts) -> str:
    """A metric name from its parts, each a ``slug`` and ``/`` between them: a method named
    "InterSAD-T w/o SEN" logs under ``intersad_t_w_o_sen/...``, never split at its slash nor a folder
    with spaces and parentheses. Empty and None parts are left out."""
    return "/".join(slug(part) or "_" for part in parts if part is not None and part != "")


def metric_name(name: str) -> str:
    """A logged name made path-safe part by part (``metric_path`` of its ``/``-separated parts):
    what every logger here writes under, and what ``rewind`` cuts, whoever built the name
    (``"DDPG/seed0/return"`` -> ``ddpg/seed0/return``); idempotent. A part with a ``/`` of its own
    (a method "w/o SEN") must come through ``metric_path``: here its slash separates parts."""
    return metric_path(*str(name).split("/"))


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
    """torchrl's ``CSVLogger``, its files with a header, its names path-safe (``metric_name``)."""

    def _create_experiment(self) -> CSVExperiment:
        return _HeadedCSVExperiment(str(Path(self.log_dir) / self.exp_name), video_format=self.video_format,
                                    video_fps=self.video_fps)

    def log_scalar(self, name: str, value: float, step: int | None = None) -> None:
        super().log_scalar(metric_name(name), value, step=step)


class WandbLogger(_TorchRLWandbLogger):
    """torchrl's ``WandbLogger``, its names path-safe as the CSV logger's (``metric_name``)."""

    def log_scalar(self, name: str, value: float, step: int | None = None, *args, **kwargs) -> None:
        super().log_scalar(metric_name(name), value, step, *args, **kwargs)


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


def log_media(logger, images: dict | None = None, tables: dict | None = None) -> bool:
    """Figures (``{name: png path}``) as ``wandb.Image`` and tables (``{name: (columns, rows)}``) as
    ``wandb.Table`` into a wandb logger's run (offline: its run directory's ``files/media``, no
    network); nothing for any other logger. True if it logged."""
    if isinstance(logger, ThreadSafeLogger):
        logger = logger.logger
    if not isinstance(logger, _TorchRLWandbLogger):
        return False
    import wandb

    payload = {metric_name(k): wandb.Image(str(path)) for k, path in (images or {}).items() if Path(path).is_file()}
    payload.update({metric_name(k): wandb.Table(columns=list(columns), data=[list(r) for r in rows])
                    for k, (columns, rows) in (tables or {}).items()})
    if payload:
        logger.experiment.log(payload)
    return bool(payload)


class _Tee:
    """A text stream that writes to ``stream`` as it is, and appends the same text to ``path``."""

    def __init__(self, stream, path: Path):
        self.stream, self.path = stream, Path(path)
        self.file = open(self.path, "a", encoding="utf-8")

    def write(self, text: str) -> int:
        written = self.stream.write(text)
        self.file.write(text)
        self.file.flush()  # the log reads as the console does, even after a kill
        return written

    def flush(self) -> None:
        self.stream.flush()
        self.file.flush()

    def __getattr__(self, name):  # isatty, fileno, encoding...: the console's
        return getattr(self.stream, name)


def hydra_log_file() -> Path | None:
    """The log file Hydra's job logging writes (``<hydra.runtime.output_dir>/<job name>.log``,
    ``hydra.run.dir`` = ``run_dir`` in the recipes), or None outside a Hydra app or with its file
    logging off."""
    from hydra.core.hydra_config import HydraConfig

    if not HydraConfig.initialized():
        return None
    files = [h.baseFilename for h in logging.getLogger().handlers if isinstance(h, logging.FileHandler)]
    return Path(files[0]) if files else None


def tee_stdout(path: str | Path | None) -> Path | None:
    """From now on, what this process prints also goes to ``path`` (appended; the console's output is
    unchanged). Once per path: a second call for another path moves the copy there. None: nothing."""
    if path is None:
        return None
    path = Path(path)
    current = sys.stdout
    if isinstance(current, _Tee):
        if current.path == path:
            return path
        current.file.close()
        current = current.stream
    sys.stdout = _Tee(current, path)
    return path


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
    root = Path(logger.experiment.log_dir) / "scalars" / metric_name(prefix)  # where log_scalar wrote it
    for path in root.rglob("*.csv") if root.is_dir() else ():
        lines = path.read_text().splitlines(keepends=True)
        kept = [line for line in lines if line == CSV_HEADER or int(line.split(",", 1)[0]) <= step]
        if len(kept) < len(lines):
            tmp = path.with_suffix(".tmp")
            tmp.write_text("".join(kept))
            tmp.replace(path)
