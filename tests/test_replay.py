"""Trajectory buffer: one item per [T] trajectory, FIFO, persistence round trips (RAM and disk)."""

import shutil
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict

from intersad import keys
from intersad.config import ConfigError
from intersad.replay import load_replay_state, make_trajectory_buffer, replay_state

T, OBS = 4, 3


def trajectories(B, start=0):
    """B trajectories whose observations encode their number (start, start+1, ...)."""
    ids = torch.arange(start, start + B, dtype=torch.float32)
    return TensorDict(
        {
            keys.OBS: ids[:, None, None].expand(B, T, OBS).clone(),
            keys.ACTION: torch.zeros(B, T, 2),
            (keys.NEXT, keys.REWARD): torch.randn(B, T, 1),
            keys.SYSTEM_INDEX: ids.long()[:, None].expand(B, T).clone(),
        },
        batch_size=[B, T],
    )


def stored_ids(buffer):
    return sorted(buffer[: len(buffer)][keys.OBS][:, 0, 0].long().tolist())


def test_extend_adds_one_item_per_trajectory_and_samples_whole_trajectories():
    buffer = make_trajectory_buffer(capacity=10, batch_size=3)
    buffer.extend(trajectories(6))
    assert len(buffer) == 6
    sample = buffer.sample()
    assert sample.batch_size == (3, T)
    obs = sample[keys.OBS]
    assert (obs == obs[:, :1, :1]).all()  # every sampled row is one intact trajectory
    assert sample[keys.SYSTEM_INDEX].shape == (3, T)


def test_full_buffer_drops_the_oldest_first():
    buffer = make_trajectory_buffer(capacity=5, batch_size=2)
    buffer.extend(trajectories(4))
    buffer.extend(trajectories(3, start=4))
    assert len(buffer) == 5
    assert stored_ids(buffer) == [2, 3, 4, 5, 6]


@pytest.mark.parametrize("on_disk", [False, True])
def test_persist_round_trip(tmp_path, on_disk):
    scratch = tmp_path / "scratch" if on_disk else None
    buffer = make_trajectory_buffer(capacity=6, scratch_dir=scratch, batch_size=2)
    buffer.extend(trajectories(4))
    buffer.extend(trajectories(3, start=4))  # wrapped: the writer's cursor must survive the trip
    if on_disk:
        assert (scratch / "observation.memmap").exists()
    buffer.dumps(tmp_path / "ckpt")

    restored = make_trajectory_buffer(capacity=6, batch_size=2)
    restored.loads(tmp_path / "ckpt")
    assert len(restored) == 6
    torch.testing.assert_close(restored[:6].exclude("index"), buffer[:6].exclude("index"))
    restored.extend(trajectories(1, start=7))
    buffer.extend(trajectories(1, start=7))
    assert stored_ids(restored) == stored_ids(buffer) == [2, 3, 4, 5, 6, 7]


def _checkpointed(ckpt, seed=None):
    """A buffer on disk at ``ckpt/storage`` and what a checkpoint keeps of it (its storage's metadata dumped)."""
    buffer = make_trajectory_buffer(capacity=8, scratch_dir=ckpt / "storage", batch_size=2, seed=seed)
    buffer.extend(trajectories(5))
    buffer.storage.dumps(ckpt / "storage")
    return buffer, replay_state(buffer, with_data=False)


def test_resume_in_place_from_a_zero_copy_checkpoint(tmp_path):
    _, state = _checkpointed(tmp_path / "ckpt")
    resumed = make_trajectory_buffer(capacity=8, scratch_dir=tmp_path / "ckpt" / "storage", batch_size=2)
    load_replay_state(resumed, state, tmp_path / "ckpt")
    assert stored_ids(resumed) == [0, 1, 2, 3, 4]
    assert resumed.sample().batch_size == (2, T)


def test_a_resume_samples_from_the_checkpoints_generator_though_a_newer_dump_is_on_disk(tmp_path):
    """Killed after a later dump and before its checkpoint: the resume samples what the run did."""
    ckpt = tmp_path / "ckpt"
    buffer, state = _checkpointed(ckpt, seed=3)
    expected = [buffer.sample()[keys.OBS][:, 0, 0].tolist() for _ in range(3)]
    buffer.extend(trajectories(2, start=5))
    buffer.storage.dumps(ckpt / "storage")  # the next checkpoint's dump, its checkpoint never written
    resumed = make_trajectory_buffer(capacity=8, scratch_dir=ckpt / "storage", batch_size=2, seed=99)
    load_replay_state(resumed, state, ckpt)
    assert len(resumed) == 5 and stored_ids(resumed) == [0, 1, 2, 3, 4]
    assert [resumed.sample()[keys.OBS][:, 0, 0].tolist() for _ in range(3)] == expected


def test_a_replay_storage_holding_a_pickled_field_is_refused_unread(tmp_path):
    """A crafted dump cannot run code on a resume: the storage is read as tensors only."""
    ckpt = tmp_path / "ckpt"
    _, state = _checkpointed(ckpt)
    metadata = (ckpt / "storage" / "storage_metadata.json").read_text()
    stored = TensorDict.load_memmap(ckpt / "storage").clone()
    stored.set_non_tensor("evil", _RunsCode(tmp_path / "ran"))  # written as a pickle
    shutil.rmtree(ckpt / "storage")
    stored.memmap(ckpt / "storage")
    (ckpt / "storage" / "storage_metadata.json").write_text(metadata)
    resumed = make_trajectory_buffer(capacity=8, scratch_dir=ckpt / "storage", batch_size=2)
    with pytest.raises(ConfigError, match="replay storage"):
        load_replay_state(resumed, state, ckpt)
    assert not (tmp_path / "ran").exists()


class _RunsCode:
    """Unpickled, it creates the file ``marker``: a stand-in for any code a pickle may run."""

    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return Path.touch, (self.marker,)


def test_a_scratch_dir_holding_a_storage_is_not_overwritten(tmp_path):
    make_trajectory_buffer(capacity=4, scratch_dir=tmp_path).extend(trajectories(2))
    with pytest.raises(RuntimeError, match="already exists"):
        make_trajectory_buffer(capacity=4, scratch_dir=tmp_path).extend(trajectories(2))


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_samples_move_to_the_requested_device():
    buffer = make_trajectory_buffer(capacity=4, batch_size=2, device="cuda")
    buffer.extend(trajectories(3).to("cuda"))
    assert buffer.sample()[keys.OBS].device.type == "cuda"
