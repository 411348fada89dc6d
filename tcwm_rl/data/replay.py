"""Replay-buffer factory: TorchRL's TensorDictReplayBuffer with a SliceSampler, the layout
check of what it is extended with, and its checkpoint adapter (TorchRL's own
``dumps``/``loads`` of the filled rows only, plus loading into a buffer of another
capacity)."""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from tensordict import NestedKey, TensorDict, TensorDictBase
from torchrl.checkpoint import CheckpointAdapter
from torchrl.data import LazyMemmapStorage, LazyTensorStorage, TensorDictReplayBuffer
from torchrl.data.replay_buffers import SliceSampler

DEFAULT_TRAJ_KEY: NestedKey = ("collector", "traj_ids")


class FilledRows:
    """A TorchRL storage save hook (``register_save_hook``) that writes the filled rows only.

    ``dumps`` writes the rows the storage holds instead of its whole capacity (a 1M-step
    buffer 1k steps into a run writes 1k rows). TorchRL sets ``shift`` (the rows filled along
    the first dim) and ``is_full`` before each ``dumps``; a full storage is written whole, in
    its own order.
    """

    shift: int | None = None
    is_full: bool | None = None

    def __call__(self, data: TensorDictBase, path: Path | None = None) -> TensorDictBase:
        return data if self.is_full else data[: self.shift]


class TrajectoryReplayBuffer(TensorDictReplayBuffer):
    """A ``TensorDictReplayBuffer`` that takes a TorchRL collector's batches as they come.

    ``[T]`` from one env, ``[E, T]`` from ``E`` envs (stored time-major in a 2-d storage, each
    env a column the SliceSampler follows, so slices run across batch boundaries). ``extend``
    checks that layout and the trajectory ids (``traj_key``: one env's own, never another's),
    and raises a ``ValueError`` that says which ``num_envs`` to build the buffer with.
    ``dumps`` writes only the filled rows (:class:`FilledRows`; read back with
    :func:`load_buffer`).

    Args:
        num_envs: the envs whose batches ``extend`` takes.
        traj_key: the key of the trajectory ids.
        **kwargs: passed to ``TensorDictReplayBuffer``.
    """

    def __init__(self, *, num_envs: int, traj_key: NestedKey, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        self.num_envs, self.traj_key = num_envs, traj_key
        self.register_save_hook(FilledRows())

    def extend(self, data: TensorDictBase, **kwargs: Any) -> torch.Tensor:
        if self.num_envs == 1 and data.ndim == 2 and data.shape[0] == 1:
            data = data[0]  # a batched env of one env: its [1, T] is one env's [T]
        envs = data.shape[0] if data.ndim == 2 else 1
        if data.ndim not in (1, 2) or envs != self.num_envs:
            fits = f"num_envs={envs}" if data.ndim in (1, 2) else "one env's [T] or [E, T] batches"
            raise ValueError(
                f"replay buffer: got a batch of shape {list(data.shape)}, but this buffer takes "
                f"{'[T]' if self.num_envs == 1 else f'[{self.num_envs}, T]'} batches (num_envs="
                f"{self.num_envs}); build it with make_replay_buffer(..., {fits})."
            )
        if envs > 1:
            ids = data.get(self.traj_key)
            rows = torch.arange(envs, device=ids.device).unsqueeze(1).expand_as(ids)
            pairs = torch.unique(torch.stack([ids.reshape(-1), rows.reshape(-1)]), dim=1)
            if pairs.shape[1] != torch.unique(ids).numel():
                raise ValueError(
                    f"replay buffer: one trajectory id of {self.traj_key} appears in several "
                    "envs of an [E, T] batch; give each env's trajectories their own ids (TorchRL's "
                    "collectors do)."
                )
        return super().extend(data, **kwargs)


def make_replay_buffer(
    capacity: int,
    slice_len: int,
    batch_size: int,
    storage_device: str | torch.device = "cpu",
    traj_key: NestedKey = DEFAULT_TRAJ_KEY,
    scratch_dir: str | None = None,
    num_envs: int = 1,
) -> TrajectoryReplayBuffer:
    """A replay buffer that samples slices of consecutive steps of one trajectory.

    ``extend`` takes ``[T]`` batches (``num_envs=1``) or a collector's ``[num_envs, T]``
    batches as they come (``TrajectoryReplayBuffer``).

    Args:
        capacity: the buffer's size, counted in steps of all envs.
        slice_len: the consecutive steps per slice.
        batch_size: the slices per sample.
        storage_device: the device of the ``LazyTensorStorage`` (or of the memmap storage).
        traj_key: the key that splits trajectories (which TorchRL's collectors write).
        scratch_dir: the folder of a ``LazyMemmapStorage`` (for pixel datasets larger than
            memory); None: a ``LazyTensorStorage`` on ``storage_device``.
        num_envs: the envs whose batches ``extend`` takes.

    Returns:
        A buffer whose ``sample()`` returns ``batch_size`` slices of ``slice_len``
        consecutive steps with batch_size ``[batch_size, slice_len]``; slices never cross
        trajectories (split by ``traj_key``).

    Raises:
        ValueError: if ``capacity`` < ``slice_len`` x ``num_envs``, or ``slice_len``,
            ``batch_size`` or ``num_envs`` < 1.
    """
    if capacity < slice_len * num_envs:
        raise ValueError(
            f"make_replay_buffer: capacity ({capacity}) < slice_len ({slice_len}) x num_envs "
            f"({num_envs})."
        )
    if slice_len < 1 or batch_size < 1 or num_envs < 1:
        raise ValueError(
            "make_replay_buffer: slice_len, batch_size and num_envs must be >= 1, got "
            f"{slice_len}, {batch_size}, {num_envs}."
        )
    ndim = 1 if num_envs == 1 else 2
    if scratch_dir is not None:
        storage = LazyMemmapStorage(
            capacity, scratch_dir=scratch_dir, device=storage_device, ndim=ndim
        )
    else:
        storage = LazyTensorStorage(capacity, device=storage_device, ndim=ndim)
    sampler = SliceSampler(
        slice_len=slice_len,
        traj_key=traj_key,
        strict_length=True,
        output_layout="batch_time",
    )
    return TrajectoryReplayBuffer(
        num_envs=num_envs,
        traj_key=traj_key,
        storage=storage,
        sampler=sampler,
        batch_size=batch_size * slice_len,
    )


def read_buffer(path: str | Path) -> TensorDictBase | None:
    """Read the steps a buffer saved with ``dumps`` holds.

    Args:
        path: the folder the buffer was saved to.

    Returns:
        The steps (all its capacity or, with :class:`FilledRows`, its filled rows), oldest
        first, in the layout ``extend`` takes (``[N]``, or ``[E, N]`` for an ``E``-env
        buffer); memory-mapped from its files, not copied. ``None`` when it was saved empty.
    """
    path = Path(path)
    storage = path / "storage"
    if not (storage / "storage_metadata.json").is_file():
        return None
    length = json.loads((storage / "storage_metadata.json").read_text())["len"]
    cursor = json.loads((path / "writer" / "metadata.json").read_text())["cursor"]
    data = TensorDict.load_memmap(storage)
    envs = data.shape[1:].numel() if data.ndim > 1 else 1  # storage [time, env] when 2-d
    steps = length // envs
    if steps == 0:
        return None
    contents = data[:steps]
    if steps == data.shape[0] and cursor % steps:  # wrapped: the oldest step is at the cursor
        contents = torch.cat([contents[cursor % steps :], contents[: cursor % steps]])
    return contents.transpose(0, 1) if data.ndim > 1 else contents


def load_buffer(buffer: TensorDictReplayBuffer, path: str | Path) -> None:
    """Fill ``buffer`` with the buffer saved at ``path``.

    TorchRL's ``loads`` (storage, writer cursor, sampler, counters) when the saved storage is
    as large as ``buffer``'s capacity; otherwise the saved steps oldest first (the newest
    ``capacity`` of them when there are more), so a resumed run may change the capacity. A
    buffer saved before it filled (its :class:`FilledRows` dump) never wrapped, so extending
    an empty buffer of its capacity with its rows puts each at its index again, the writer's
    cursor after the last: the buffer as it was.

    Args:
        buffer: the buffer to fill.
        path: the folder the buffer was saved to.
    """
    path = Path(path)
    saved = path / "storage" / "storage_metadata.json"
    if saved.is_file():
        shape = TensorDict.load_memmap(path / "storage").shape[: buffer.storage.ndim]
        if shape.numel() == buffer.storage.max_size:
            buffer.loads(path)
            return
    buffer.empty()
    contents = read_buffer(path)
    if contents is not None:
        keep = buffer.storage.max_size // (contents.shape[0] if contents.ndim > 1 else 1)
        buffer.extend(contents[..., -keep:])


class ReplayBufferAdapter(CheckpointAdapter):
    """``torchrl.checkpoint`` adapter of a replay buffer.

    Its own ``dumps`` (memory-mapped storage, writer, sampler) into the checkpoint's folder,
    ``load_buffer`` back.
    """

    adapter_id = "tcwm_rl.replay_buffer"

    def save(
        self,
        component: TensorDictReplayBuffer,
        path: Path,
        *,
        args: tuple[Any, ...],
        kwargs: Mapping[str, Any],
    ) -> None:
        path.mkdir(parents=True, exist_ok=True)
        if len(component):  # TorchRL cannot dump a storage that was never written to
            component.dumps(path)

    def load(
        self,
        component: TensorDictReplayBuffer,
        path: Path,
        *,
        map_location: Any,
        tensor_load_kwargs: Mapping[str, Any],
        args: tuple[Any, ...],
        kwargs: Mapping[str, Any],
    ) -> None:
        load_buffer(component, path)
