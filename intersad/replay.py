"""The experience replay of InterSAD: a buffer of whole probing trajectories.

One item is one system's trajectory, a TensorDict of batch ``[T]``; extending with a fleet's
``[B, T]`` batch adds B items, and sampling returns ``[batch_size, T]``. When full, the oldest
trajectories are overwritten first (FIFO, as the paper's ERM). The buffer stores what it is given
and must not transform it (no normalisation, no reward shaping).
"""

from __future__ import annotations

from pathlib import Path

import torch
from tensordict import TensorDict
from torchrl.data import LazyMemmapStorage, TensorDictReplayBuffer
from torchrl.envs import DeviceCastTransform

from intersad.config import ConfigError


def make_trajectory_buffer(
    capacity: int = 1_000_000,
    scratch_dir: str | None = None,
    batch_size: int = 32,
    device: str | torch.device = "cpu",
    *,
    seed: int | None = None,
    auto_cleanup: bool | None = None,
) -> TensorDictReplayBuffer:
    """``TensorDictReplayBuffer`` over ``LazyMemmapStorage(capacity)`` of ``[T]`` trajectories.

    Storage: memory-mapped files in ``scratch_dir`` on disk, or in RAM (/dev/shm) when
    ``scratch_dir`` is None. torchrl removes the /dev/shm files at exit but keeps the files of a
    given ``scratch_dir`` unless ``auto_cleanup=True``; a ``scratch_dir`` must not already hold a
    storage (torchrl refuses to overwrite it), except when resuming from it as below.

    Samples are uniform with replacement and are moved to ``device`` (the storage itself stays on
    CPU, which memmap requires). With ``seed`` they are drawn from a generator of the buffer's
    own, not torch's global one, so a run's samples do not depend on what else draws in the
    process (the members of a population, ``intersad.population``).

    Persistence for resuming a run: ``replay_state`` / ``load_replay_state`` (what a checkpoint
    keeps), with the trajectories read in place from a storage at ``scratch_dir=path / "storage"``
    whose metadata torchrl's ``buffer.storage.dumps(path / "storage")`` wrote (zero-copy). A storage
    anywhere else would be copied whole, ``capacity`` trajectories whether filled or not (at the
    paper's 1e6, gigabytes per dump): checkpoint a large buffer the zero-copy way.
    """
    storage = LazyMemmapStorage(int(capacity), scratch_dir=scratch_dir, auto_cleanup=auto_cleanup)
    generator = None if seed is None else torch.Generator().manual_seed(int(seed))
    buffer = TensorDictReplayBuffer(storage=storage, batch_size=int(batch_size), generator=generator)
    buffer.generator = generator  # torchrl keeps it privately; a checkpoint saves its state
    if torch.device(device).type != "cpu":
        buffer.append_transform(DeviceCastTransform(device, orig_device="cpu"))
    return buffer


def replay_state(buffer: TensorDictReplayBuffer, with_data: bool) -> dict:
    """What a checkpoint keeps of ``buffer``: its length and writer position, and with ``with_data``
    a copy of the filled storage.

    Without the data, a resume reads the trajectories from the on-disk storage in place: exact as
    long as no slot saved in the checkpoint is overwritten before the next one, i.e. the buffer
    does not wrap. A buffer that can wrap before the run ends must be saved ``with_data``.
    """
    n = len(buffer)
    data = None
    if with_data and n:  # plain tensors (a checkpoint is loaded with weights_only=True, which takes no TensorDict)
        stored = buffer.storage.get(torch.arange(n))
        data = {"tensors": stored.clone().to_dict(), "batch_size": list(stored.batch_size)}
    generator = getattr(buffer, "generator", None)
    return {"len": n, "writer": buffer.writer.state_dict(), "data": data, "with_data": with_data,
            "generator": None if generator is None else generator.get_state()}


def load_replay_state(buffer: TensorDictReplayBuffer, state: dict, dump_dir=None) -> None:
    """Put ``buffer`` back where ``replay_state`` found it (reading ``dump_dir``'s storage in place if
    no data was saved).

    Only the storage is read from disk, and only as tensors: torchrl's ``ReplayBuffer.loads`` would
    also unpickle the dump's ``prefetch.pkl`` (code, in a crafted directory) and install a new
    generator of the dump's, which may be newer than the checkpoint (a kill between the two writes)."""
    if state["data"] is not None:
        data = state["data"]
        buffer.storage.set(torch.arange(state["len"]), TensorDict(data["tensors"], batch_size=data["batch_size"]))
    elif state["len"]:
        storage = Path(dump_dir) / "storage"
        try:
            TensorDict.load_memmap(storage, allow_pickle=False)  # refuses a pickled field before torchrl reads it
        except Exception as e:
            raise ConfigError(f"{storage}: the replay storage this checkpoint reads in place is missing or damaged "
                             f"({str(e).splitlines()[0] if str(e) else type(e).__name__})") from e
        buffer.storage.loads(storage)
    # The on-disk storage may be newer than the checkpoint: the checkpoint's length and cursor are
    # the truth; slots past them are ignored and rewritten.
    buffer.storage._len = state["len"]
    buffer.writer.load_state_dict(state["writer"])
    if state.get("generator") is not None:
        buffer.generator.set_state(state["generator"])
        buffer.set_rng(buffer.generator)  # the generator the buffer samples with is the one restored
