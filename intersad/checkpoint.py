"""Checkpoints: resume an interrupted training, score a new fleet with a trained policy.

A checkpoint is one ``torch.save`` file per trained method that holds data only: the modules'
weights (state dicts), how each module was built (``builds``: the registry part, its config value
and the sizes it was given, recorded by ``components.registry.build``), the optimizers' states,
the iteration reached, the RNG states, the replay buffer's length and writer position, the body it
was trained on, the run's config and its signature. It is read with ``torch.load(weights_only=True)``,
which unpickles tensors and plain containers only, so a file crafted to run code when opened is
refused, as is a checkpoint of an older format that held whole pickled modules. A module is
rebuilt from its ``builds`` entry; a ``_target_`` that a checkpoint names (in its config or its
builds) must be a class deriving from one of ``SAFE_BASES``, checked before anything is built.

A checkpoint is written to a temporary file, synced, and renamed over the previous one: a resume
finds either the whole new checkpoint or the whole previous one. It stores its run's signature (a
hash of the settings a resume may not change) and a resume refuses a file of another run.

The replay buffer's trajectories stay in its memmap storage at ``<dir>/storage`` (its metadata
dumped in place with torchrl's storage ``dumps``, no copy; any other place would copy the whole
pre-allocated storage, gigabytes at the paper's capacity of 1e6). Whatever the storage holds past
the checkpoint's length is ignored on a resume. A buffer that wraps around overwrites slots the
checkpoint still needs, so it is saved with a copy of its data (``replay_data=True``).
"""

from __future__ import annotations

import os
import pickle
from pathlib import Path

import torch

from intersad.config import ConfigError
from intersad.replay import load_replay_state, replay_state

#: what this version writes and reads (1: the modules themselves pickled, refused now)
FORMAT = 2
#: the classes a checkpoint may name to be built (``_target_``): networks, environments, detectors.
#: Anything else (a function such as ``os.system``, a class such as ``subprocess.Popen``) is refused:
#: built with the checkpoint's arguments, it could run any command.
SAFE_BASES = ("torch.nn.modules.module.Module", "torchrl.envs.common.EnvBase", "sklearn.base.BaseEstimator",
              "pyod.models.base.BaseDetector")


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
        signature: the run's signature (``intersad.run.run_signature``), stored in every file and
            checked on resume: a checkpoint copied from another run is refused.
    """

    def __init__(self, directory: str | os.PathLike, body: str, config: dict | None = None,
                 signature: str | None = None):
        self.directory = Path(directory)
        self.body = body
        self.config = config or {}
        self.signature = signature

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
            "format": FORMAT,
            "body": self.body,
            "config": self.config,
            "signature": self.signature,
            "iteration": iteration,
            "done": done,
            "builds": builds(modules),
            "state_dicts": {name: m.state_dict() for name, m in modules.items()},
            "optimizers": {name: o.state_dict() for name, o in optimizers.items()},
            "torch_rng": torch.get_rng_state(),
            "env_rng": None if env is None else env.episode_rng_state,
            "replay": None if buffer is None else replay_state(buffer, with_data=replay_data),
            "extra": extra or {},
        }
        if buffer is not None and not replay_data and len(buffer):
            # the storage's metadata (its data is already in place); nothing of torchrl's pickled
            # buffer dump (prefetch.pkl): the checkpoint holds the writer and sampler states
            buffer.storage.dumps(replay_dump_dir(buffer) / "storage")
        return state

    def load(self) -> dict:
        return load_checkpoint(self.path, body=self.body, signature=self.signature)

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


def builds(modules: dict) -> dict:
    """``{"policy": spec, "model_loss.encoder": spec, ...}``: how each module, or network inside one,
    was built (its ``build_spec``, set by ``components.registry.build``) and where its weights lie in
    its module's state dict (``"weights"``, a key prefix), so that it can be rebuilt and loaded
    without pickling the module. A torchrl loss keeps its networks out of its submodules
    (``convert_to_functional``), their weights under ``<network>_params``."""
    out = {}
    for name, module in modules.items():
        for sub, m in module.named_modules():
            if getattr(m, "build_spec", None) is not None:
                out[".".join(filter(None, (name, sub)))] = {**m.build_spec, "weights": f"{sub}." if sub else ""}
        for attr, m in vars(module).items():
            if isinstance(m, torch.nn.Module) and getattr(m, "build_spec", None) is not None:
                out[f"{name}.{attr}"] = {**m.build_spec, "weights": f"{attr}_params."}
    return out


def atomic_save(obj, path: Path) -> None:
    """``torch.save`` to ``path`` all or nothing: a temporary file, synced to disk, renamed over ``path``."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    with open(tmp, "wb") as f:
        torch.save(obj, f)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def load_data(path: Path, remedy: str) -> object:
    """``torch.load(path, weights_only=True)``: tensors and plain containers, never code; a file
    holding anything else (a pickled object, which could run code when loaded) is refused, and so
    is a damaged one, each in one line ending with ``remedy`` (what to do)."""
    try:
        return torch.load(path, weights_only=True)
    except pickle.UnpicklingError as e:
        if "weights only" in str(e).lower():  # it met an object: crafted to run code, or an older format
            raise CheckpointError(f"{path}: refused, it holds pickled Python objects, not only data (a file crafted "
                                  f"to run code when opened, or one written by an older InterSAD); {remedy}") from None
        raise CheckpointError(f"{path}: unreadable ({str(e).splitlines()[0]}); it is damaged: {remedy}") from e
    except Exception as e:  # truncated, corrupt, or not a torch file at all
        reason = str(e).splitlines()[0] if str(e) else type(e).__name__
        raise CheckpointError(f"{path}: unreadable ({reason}); it is damaged: {remedy}") from e


def check_targets(value, path: Path, where: str = "") -> None:
    """Refuse a ``_target_`` (anywhere in ``value``) that is not a class deriving from ``SAFE_BASES``,
    before anything is built from it. Resolving a target imports its module (an installed package's,
    as any config's ``_target_`` does); nothing is called."""
    if isinstance(value, dict):
        target = value.get("_target_")
        if target is not None:
            problem = _unsafe(target)
            if problem:
                raise CheckpointError(f"{path}: refused, {where or 'it'} names _target_ {target!r}, {problem}; a "
                                      f"checkpoint may build only classes deriving from {', '.join(SAFE_BASES)}")
        for k, v in value.items():
            check_targets(v, path, f"{where}.{k}" if where else str(k))
    elif isinstance(value, (list, tuple)):
        for i, v in enumerate(value):
            check_targets(v, path, f"{where}[{i}]")


def _unsafe(target) -> str | None:
    from hydra.utils import get_object

    if not isinstance(target, str):
        return "not a dotted class path"
    try:
        obj = get_object(target)
    except Exception:  # hydra's own error for a path that names nothing
        return "which does not import here"
    if not isinstance(obj, type):
        return f"a {type(obj).__name__}, not a class"
    names = {f"{c.__module__}.{c.__qualname__}" for c in obj.__mro__}
    return None if names & set(SAFE_BASES) else "a class of none of the kinds a checkpoint builds"


def replay_dump_dir(buffer) -> Path:
    """Where ``buffer`` is dumped: the parent of its on-disk storage, so the dump is zero-copy."""
    scratch = getattr(buffer.storage, "scratch_dir", None)
    if scratch is None or Path(scratch).name != "storage":
        raise ValueError(
            "a checkpointed replay buffer needs its storage on disk in a directory named 'storage' "
            f"(make_trajectory_buffer(scratch_dir=<dir>/'storage')), got scratch_dir={scratch!r}"
        )
    return Path(scratch).parent


def load_checkpoint(path: str | os.PathLike, body: str | None = None, signature: str | None = None) -> dict:
    """Read a checkpoint as data only (``load_data``) and check it before anything in it is used:
    its format, its keys, every ``_target_`` it names (``check_targets``); with ``body``, refuse one
    trained on another kind of system; with ``signature``, one of another run."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no checkpoint file there")
    state = load_data(path, "delete it to retrain that method")
    missing = [k for k in ("format", "body", "config", "builds", "state_dicts", "iteration")
               if not isinstance(state, dict) or k not in state]
    if missing:
        raise CheckpointError(f"{path}: not an InterSAD method checkpoint (no {', '.join(missing)}); score.py takes "
                              f"a checkpoints/<method>/[seed<S>/]checkpoint.pt file")
    if state["format"] != FORMAT:
        raise CheckpointError(f"{path}: checkpoint format {state['format']!r}, this InterSAD reads format {FORMAT}: "
                              f"retrain, or score it with the version that wrote it")
    check_targets(state["config"], path, "its config")
    check_targets(state["builds"], path, "its builds")
    check_targets(state.get("extra", {}), path, "its extra")  # a search's detector choice is built from there
    if body is not None and state["body"] != body:
        raise BodyMismatchError(
            f"checkpoint {path} was trained on body '{state['body']}', this run uses body '{body}'"
        )
    if signature is not None and state.get("signature") != signature:
        raise CheckpointError(f"{path}: a checkpoint of another run (run signature {state.get('signature')}, this "
                              f"run's {signature}): it was copied in from elsewhere; delete it to retrain that method")
    return state
