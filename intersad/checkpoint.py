"""Checkpoints: resume an interrupted training, score a new fleet with a trained policy.

A checkpoint is one ``torch.save`` file per trained method, holding the modules themselves (so a
user's own encoder scores without its recipe), their optimizers, the iteration reached, the RNG
states, the replay buffer's length and writer position, the body it was trained on and the run's
config. It is written to a temporary file, synced, and renamed over the previous one: a resume
finds either the whole new checkpoint or the whole previous one.

The replay buffer's trajectories stay in its memmap storage at ``<dir>/storage`` (dumped in place
with torchrl's ``dumps`` to ``<dir>``, no copy; any other place would copy the whole pre-allocated
storage, gigabytes at the paper's capacity of 1e6). Whatever the storage holds past the
checkpoint's length is ignored on a resume. A buffer that wraps around overwrites slots the
checkpoint still needs, so it is saved with a copy of its data (``replay_data=True``).
"""

from __future__ import annotations

import os
from pathlib import Path

import torch

from intersad.config import ConfigError
from intersad.replay import load_replay_state, replay_state


class CheckpointError(ConfigError):
    """A checkpoint file that is missing, unreadable (truncated, corrupt) or not an InterSAD checkpoint."""


class BodyMismatchError(CheckpointError):
    """A checkpoint trained on one kind of system was loaded for another."""


class Checkpointer:
    """Saves and restores one training run under ``directory``.

    Args:
        directory: where ``checkpoint.pt`` and the ``replay`` dump live.
        body: the name of the system kind trained on (e.g. ``"cheetah"``); checked on resume.
        config: the run's config as a plain dict, stored for scoring later.
    """

    def __init__(self, directory: str | os.PathLike, body: str, config: dict | None = None):
        self.directory = Path(directory)
        self.body = body
        self.config = config or {}

    @property
    def path(self) -> Path:
        return self.directory / "checkpoint.pt"

    def exists(self) -> bool:
        return self.path.exists()

    def save(self, **kw) -> None:
        """Write the checkpoint (``snapshot``'s arguments) atomically."""
        atomic_save(self.snapshot(**kw), self.path)

    def snapshot(self, *, iteration: int, modules: dict, optimizers: dict, env=None, buffer=None, done=False,
                 extra: dict | None = None, replay_data: bool = False) -> dict:
        """What the checkpoint holds now; ``replay_data`` also copies the buffer's trajectories into it."""
        self.directory.mkdir(parents=True, exist_ok=True)
        state = {
            "body": self.body,
            "config": self.config,
            "iteration": iteration,
            "done": done,
            "modules": modules,
            "state_dicts": {name: m.state_dict() for name, m in modules.items()},
            "optimizers": {name: o.state_dict() for name, o in optimizers.items()},
            "torch_rng": torch.get_rng_state(),
            "env_rng": None if env is None else env.episode_rng_state,
            "replay": None if buffer is None else replay_state(buffer, with_data=replay_data),
            "extra": extra or {},
        }
        if buffer is not None and not replay_data and len(buffer):
            buffer.dumps(replay_dump_dir(buffer))  # the storage's metadata; its data is already in place
        return state

    def load(self) -> dict:
        return load_checkpoint(self.path, body=self.body)

    def restore(self, *, modules: dict, optimizers: dict, env=None, buffer=None) -> dict:
        """Load the saved state into live objects; returns the checkpoint dict."""
        return self.apply(self.load(), modules=modules, optimizers=optimizers, env=env, buffer=buffer)

    def apply(self, state: dict, *, modules: dict, optimizers: dict, env=None, buffer=None) -> dict:
        """Put a ``snapshot`` back into live objects."""
        for name, module in modules.items():
            module.load_state_dict(state["state_dicts"][name])
        for name, optimizer in optimizers.items():
            optimizer.load_state_dict(state["optimizers"][name])
        torch.set_rng_state(state["torch_rng"])
        if env is not None and state["env_rng"] is not None:
            env.set_rng_state(state["env_rng"])
        if buffer is not None:
            if state.get("replay") is None:
                raise CheckpointError(f"{self.path}: saved without a replay buffer, and this run trains with one")
            saved = state["replay"]
            load_replay_state(buffer, saved, None if saved["with_data"] else replay_dump_dir(buffer))
        return state


def atomic_save(obj, path: Path) -> None:
    """``torch.save`` to ``path`` all or nothing: a temporary file, synced to disk, renamed over ``path``."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    with open(tmp, "wb") as f:
        torch.save(obj, f)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def replay_dump_dir(buffer) -> Path:
    """Where ``buffer`` is dumped: the parent of its on-disk storage, so the dump is zero-copy."""
    scratch = getattr(buffer.storage, "scratch_dir", None)
    if scratch is None or Path(scratch).name != "storage":
        raise ValueError(
            "a checkpointed replay buffer needs its storage on disk in a directory named 'storage' "
            f"(make_trajectory_buffer(scratch_dir=<dir>/'storage')), got scratch_dir={scratch!r}"
        )
    return Path(scratch).parent


def load_checkpoint(path: str | os.PathLike, body: str | None = None) -> dict:
    """Read a checkpoint; with ``body``, refuse one trained on another kind of system."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no checkpoint file there")
    try:
        # not weights_only: the checkpoint holds the modules themselves (a user's encoder class included)
        state = torch.load(path, weights_only=False)
    except Exception as e:  # truncated, corrupt, or not a torch file at all
        reason = str(e).splitlines()[0] if str(e) else type(e).__name__
        raise CheckpointError(f"{path}: unreadable ({reason}); it is damaged: delete it to retrain that method") from e
    missing = [k for k in ("body", "config", "modules", "iteration") if not isinstance(state, dict) or k not in state]
    if missing:
        raise CheckpointError(f"{path}: not an InterSAD method checkpoint (no {', '.join(missing)}); score.py takes "
                              f"a checkpoints/<method>/[seed<S>/]checkpoint.pt file")
    if body is not None and state["body"] != body:
        raise BodyMismatchError(
            f"checkpoint {path} was trained on body '{state['body']}', this run uses body '{body}'"
        )
    return state
