"""Replay-buffer factory: TorchRL's TensorDictReplayBuffer with a SliceSampler."""

from __future__ import annotations

import torch
from tensordict import NestedKey, TensorDictBase
from torchrl.data import LazyMemmapStorage, LazyTensorStorage, TensorDictReplayBuffer
from torchrl.data.replay_buffers import SliceSampler

DEFAULT_TRAJ_KEY: NestedKey = ("collector", "traj_ids")


def make_replay_buffer(
    capacity: int,
    slice_len: int,
    batch_size: int,
    storage_device: str | torch.device = "cpu",
    traj_key: NestedKey = DEFAULT_TRAJ_KEY,
    scratch_dir: str | None = None,
) -> TensorDictReplayBuffer:
    """A buffer whose ``sample()`` returns ``batch_size`` slices of ``slice_len`` consecutive
    steps with batch_size ``[batch_size, slice_len]``; slices never cross trajectories
    (split by ``traj_key``, which TorchRL's collectors write).

    Storage is a ``LazyTensorStorage`` on ``storage_device``, or a ``LazyMemmapStorage`` in
    ``scratch_dir`` when given (for pixel datasets larger than memory).
    """
    if capacity < slice_len:
        raise ValueError(f"make_replay_buffer: capacity ({capacity}) < slice_len ({slice_len}).")
    if slice_len < 1 or batch_size < 1:
        raise ValueError(
            f"make_replay_buffer: slice_len and batch_size must be >= 1, got {slice_len}, {batch_size}."
        )
    if scratch_dir is not None:
        storage = LazyMemmapStorage(capacity, scratch_dir=scratch_dir, device=storage_device)
    else:
        storage = LazyTensorStorage(capacity, device=storage_device)
    sampler = SliceSampler(
        slice_len=slice_len,
        traj_key=traj_key,
        strict_length=True,
        output_layout="batch_time",
    )
    return TensorDictReplayBuffer(
        storage=storage, sampler=sampler, batch_size=batch_size * slice_len
    )


def buffer_snapshot(buffer: TensorDictReplayBuffer) -> TensorDictBase | None:
    """The buffer's contents, oldest first (``None`` when empty): what a checkpoint stores,
    so a resumed run may use another capacity."""
    n = len(buffer)
    if n == 0:
        return None
    data = buffer.storage[torch.arange(n)]
    cursor = getattr(buffer.writer, "_cursor", 0) % n if n == buffer.storage.max_size else 0
    if cursor:  # the round-robin writer wrapped: the oldest item sits at the cursor
        data = torch.cat([data[cursor:], data[:cursor]])
    return data.clone()


def restore_buffer(buffer: TensorDictReplayBuffer, snapshot: TensorDictBase | None) -> None:
    """Empty ``buffer`` and write ``snapshot`` back in order (the newest items win when it is
    larger than the buffer's capacity)."""
    buffer.empty()
    if snapshot is not None:
        buffer.extend(snapshot)
