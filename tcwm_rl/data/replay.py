"""Replay-buffer factory: TorchRL's TensorDictReplayBuffer with a SliceSampler (uniform, or
prioritised as TD-MPC's), the layout check of what it is extended with, and its checkpoint
adapter (TorchRL's own ``dumps``/``loads`` of the filled rows only, plus loading into a
buffer of another capacity)."""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import NestedKey, TensorDict, TensorDictBase
from torchrl.checkpoint import CheckpointAdapter
from torchrl.data import LazyMemmapStorage, LazyTensorStorage, TensorDictReplayBuffer
from torchrl.data.replay_buffers import PrioritizedSliceSampler, SliceSampler
from torchrl.data.replay_buffers.samplers import (
    CudaSumSegmentTreeFp32,
    PrioritizedSampler,
    SumSegmentTreeFp32,
)
from torchrl.data.replay_buffers.storages import Storage
from torchrl.data.replay_buffers.utils import unravel_index
from torchrl.envs.transforms import DeviceCastTransform

DEFAULT_TRAJ_KEY: NestedKey = ("collector", "traj_ids")
# The key of a prioritised sample's importance weights ([B, T]; TorchRL's own name).
PRIORITY_WEIGHT_KEY = "priority_weight"


@dataclass(frozen=True)
class PrioritySettings:
    """Prioritised experience replay (Schaul et al. 2016) as TD-MPC's ``ReplayBuffer`` uses it.

    Attributes:
        alpha: the priority exponent of the sampling probabilities (0: uniform).
        beta: the importance-weight exponent (0: no correction, 1: full correction).
        eps: added to each priority a slice is given, so none is zero.
    """

    alpha: float = 0.6
    beta: float = 0.4
    eps: float = 1e-6

    def __post_init__(self) -> None:
        if not self.alpha >= 0:
            raise ValueError(
                f"PrioritySettings.alpha must be >= 0 (0 samples uniformly; TD-MPC uses 0.6), "
                f"got {self.alpha}."
            )
        if not 0 <= self.beta <= 1:
            raise ValueError(
                f"PrioritySettings.beta must be in [0, 1] (TD-MPC uses 0.4), got {self.beta}."
            )
        if not self.eps > 0:
            raise ValueError(
                f"PrioritySettings.eps must be > 0 (TD-MPC uses 1e-6), got {self.eps}."
            )


class _TensorTree:
    """A flat-tensor stand-in for TorchRL's compiled sum / min segment trees (their
    ``[]``, ``query`` and ``scan_lower_bound``), for when torchrl's C++ extension does not load
    (the torchrl 0.15.0 wheel's does not with torch 2.13): O(capacity) per draw, not O(log)."""

    def __init__(
        self, capacity: int, reduce: str, dtype: torch.dtype, device: torch.device | None
    ) -> None:
        self.reduce, self.device = reduce, torch.device(device or "cpu")
        empty = 0.0 if reduce == "sum" else torch.finfo(dtype).max  # the trees' identities
        self.values = torch.full((capacity,), empty, dtype=dtype, device=self.device)

    def __getitem__(self, index: Any) -> Any:
        if isinstance(index, np.ndarray):  # numpy in, numpy out (as the compiled trees)
            return self.values[torch.from_numpy(index).to(self.device)].cpu().numpy()
        if isinstance(index, torch.Tensor):
            return self.values[index.to(self.device)]
        return self.values[int(index)].item()

    def __setitem__(self, index: Any, value: Any) -> None:
        if isinstance(index, np.ndarray):
            index = torch.from_numpy(index)
        index = torch.as_tensor(index, device=self.device)
        self.values[index] = torch.as_tensor(value, dtype=self.values.dtype, device=self.device)

    def query(self, left: Any, right: Any) -> float:
        values = self.values[int(left) : int(right)]
        return (values.double().sum() if self.reduce == "sum" else values.min()).item()

    def scan_lower_bound(self, mass: Any) -> Any:
        """The first index whose running sum exceeds each ``mass`` (so never an empty entry)."""
        cumsum = self.values.double().cumsum(0)
        below_total = torch.nextafter(cumsum[-1], cumsum.new_zeros(()))
        masses = torch.as_tensor(mass, dtype=torch.float64, device=self.device)
        index = torch.searchsorted(cumsum, masses.clamp_max(below_total), side="right")
        return index.cpu().numpy() if isinstance(mass, np.ndarray) else index


class PrioritizedTrajectorySampler(PrioritizedSliceSampler):
    """TorchRL's ``PrioritizedSliceSampler`` with TD-MPC's replay rules (its ``ReplayBuffer``).

    A slice's priority is its start step's; a sample is ``[B, T]`` (``output_layout=
    "batch_time"``) and carries ``"index"`` ``[B, T, storage ndim]`` (the storage coordinates;
    ``[:, 0]`` are the starts :func:`update_slice_priorities` sets) and ``"priority_weight"``
    ``[B, T]`` (the slice's weight along T): ``w = (N P(i)) ** -beta`` over the batch's max.
    Where it differs from TorchRL's sampler:

    - weights: normalised by the batch's max (the reference's) in :meth:`sample`, not by the
      buffer's least probability (TorchRL's, over every stored step, starts or not).
    - new steps enter at the highest priority of the slice starts held (the reference's
      current max, 1.0 for the first; set by :meth:`hold_entry_priority`), not TorchRL's
      highest ever.
    - draws come from torch's global RNG (TorchRL's CPU trees draw from numpy's), so
      ``torch.manual_seed`` and a checkpointed torch RNG fix them, as the uniform sampler's.
    - TorchRL's compiled priority trees, or :class:`_TensorTree` where they do not load.
    - :meth:`loads` keeps this sampler's alpha, beta, eps (TorchRL's takes the saved ones).

    Args:
        max_capacity: the buffer's capacity.
        slice_len: the consecutive steps per slice.
        traj_key: the key of the trajectory ids.
        settings: alpha, beta, eps.
    """

    def __init__(
        self, max_capacity: int, slice_len: int, traj_key: NestedKey, settings: PrioritySettings
    ) -> None:
        super().__init__(
            max_capacity=max_capacity,
            alpha=settings.alpha,
            beta=settings.beta,
            eps=settings.eps,
            slice_len=slice_len,
            traj_key=traj_key,
            strict_length=True,
        )
        # PrioritizedSliceSampler's __init__ takes no output_layout; its sample honours it
        self.output_layout = "batch_time"
        self.settings = settings
        self._entry_priority = 1.0

    def _init(self) -> None:
        cuda = self._device is not None and self._device.type == "cuda"
        if (CudaSumSegmentTreeFp32 if cuda else SumSegmentTreeFp32) is not None:
            return super()._init()
        self._sum_tree = _TensorTree(self._max_capacity, "sum", self.dtype, self._device)
        self._min_tree = _TensorTree(self._max_capacity, "min", self.dtype, self._device)
        self._max_priority = None

    @property
    def _rng(self) -> torch.Generator | None:
        generator = self.__dict__.get("_generator")
        if generator is None and self.device.type == "cpu":
            return torch.default_generator  # not None: TorchRL's CPU path would use numpy's
        return generator

    @_rng.setter
    def _rng(self, generator: torch.Generator | None) -> None:
        self.__dict__["_generator"] = generator

    @property
    def default_priority(self) -> float:
        return self._entry_priority

    def hold_entry_priority(self, storage: Storage) -> None:
        """Set the priority the steps written next enter at: the highest that a slice start
        in ``storage`` holds (the steps about to be overwritten included, as the reference's
        ``add``), so they weigh as that start does; 1.0 when there is none."""
        self._entry_priority = 1.0
        if len(storage) == 0 or self._alpha == 0:  # alpha 0: every priority weighs the same
            return
        held = torch.as_tensor(self._sum_tree[torch.arange(len(storage))]).double()
        held[self._invalid_starts(storage).to(held.device)] = 0.0
        top = held.max().item()
        if top > 0:  # the trees hold (priority + eps) ** alpha
            self._entry_priority = max(top ** (1 / self._alpha) - self._eps, 0.0)

    def _preceding_stop_idx(
        self,
        storage: Storage,
        lengths: torch.Tensor,
        seq_length: int,
        start_idx: torch.Tensor,
    ) -> torch.Tensor:
        """TorchRL's steps no slice starts at (each trajectory's last ``seq_length - 1``, as
        flat indices of the trajectories' order), without its Python loop over trajectories
        (24 ms a draw at 1,000 of them); strict length and no span, as this sampler is."""
        lengths = lengths.cpu()
        forbidden = lengths.clamp_max(seq_length - 1)
        first = torch.repeat_interleave(lengths.cumsum(0) - forbidden, forbidden)
        within = torch.arange(int(forbidden.sum())) - torch.repeat_interleave(
            forbidden.cumsum(0) - forbidden, forbidden
        )
        stops = first + within
        if storage._is_full:
            stops = self._wrap_within_columns(stops, start_idx, time_length=storage.shape[0])
        return stops

    def _invalid_starts(self, storage: Storage) -> torch.Tensor:
        """The flat indices no slice starts at (each trajectory's last ``slice_len - 1``
        steps), found as TorchRL's ``sample`` finds them."""
        start_idx, _, lengths = self._get_stop_and_length(storage)
        stops = self._preceding_stop_idx(storage, lengths, self.slice_len, start_idx)
        if storage.ndim > 1:  # from the [env, time] order of the lengths to the storage's
            coords = unravel_index(stops, (storage.shape[-1], *storage.shape[:-1]))
            coords = (coords[-1], *coords[:-1])
            stops = torch.as_tensor(
                np.ravel_multi_index([c.numpy() for c in coords], storage.shape)
            )
        return stops

    def sample(self, storage: Storage, batch_size: int) -> tuple[Any, dict]:
        index, info = super().sample(storage, batch_size)
        # TorchRL's weights are (p_i / p_min) ** -beta, flat: over their max they are the
        # reference's (N P(i)) ** -beta / max over the batch; [B, T] as the index
        weight = info[PRIORITY_WEIGHT_KEY].reshape(index[0].shape)
        info[PRIORITY_WEIGHT_KEY] = weight / weight.max()
        return index, info

    def loads(self, path: str | Path) -> None:
        super().loads(path)
        # the alpha setter re-expresses the loaded trees with the saved eps, then eps is ours
        self.alpha = self.settings.alpha
        self.beta, self._eps = self.settings.beta, self.settings.eps


class TaskBalancedSliceSampler(SliceSampler):
    """TorchRL's ``SliceSampler`` (strict length, ``[B, T]``) drawing the same number of slices
    from each task's trajectories: the multi-task replay of one buffer, whatever each task's
    share of the steps.

    The tasks are the ``task_key`` values at the trajectories' first steps; each of the ``K``
    tasks held gets ``B // K`` slices (the remainder to tasks drawn without repeats), each from
    one of that task's trajectories drawn uniformly, then a start drawn uniformly within it
    (TorchRL's rule). Subclassed because ``SliceSampler`` draws trajectories uniformly over all.

    Args:
        slice_len: the consecutive steps per slice.
        traj_key: the key of the trajectory ids.
        task_key: the key of the task index (int ``[..., 1]``).
    """

    def __init__(self, slice_len: int, traj_key: NestedKey, task_key: NestedKey = "task") -> None:
        super().__init__(
            slice_len=slice_len, traj_key=traj_key, strict_length=True, output_layout="batch_time"
        )
        self.task_key = task_key

    def sample(self, storage: Storage, batch_size: int) -> tuple[Any, dict]:
        start_idx, stop_idx, lengths = self._get_stop_and_length(storage)
        seq_length, num_slices = self._adjusted_batch_size(batch_size)
        long_enough = lengths >= seq_length  # filtered here: TorchRL's filter dedups traj_idx
        if not long_enough.any():
            raise RuntimeError(
                f"TaskBalancedSliceSampler: no trajectory holds {seq_length} steps yet."
            )
        start_idx, stop_idx = start_idx[long_enough], stop_idx[long_enough]
        lengths = lengths[long_enough]
        traj_idx = self._balanced_trajectories(
            self._trajectory_tasks(storage, start_idx), num_slices
        )
        return self._sample_slices(
            lengths,
            start_idx,
            stop_idx,
            seq_length,
            num_slices,
            storage_length=storage.shape[0],
            traj_idx=traj_idx,
            storage=storage,
        )

    def _trajectory_tasks(self, storage: Storage, start_idx: torch.Tensor) -> torch.Tensor:
        """The task of each trajectory ``[N]``: ``task_key`` at its first step."""
        # TensorStorage's private ``_storage`` (the stored TensorDict): one key read, not a row
        column = storage._storage.get(self.task_key)
        return column[tuple(start_idx.to(column.device).unbind(-1))].reshape(-1).cpu()

    def _balanced_trajectories(self, tasks: torch.Tensor, num_slices: int) -> torch.Tensor:
        """``num_slices`` trajectory indices, the same count per task (+ one for some)."""
        held = torch.unique(tasks)
        per_task = torch.full((held.numel(),), num_slices // held.numel())
        extra = torch.randperm(held.numel(), generator=self._rng)[: num_slices % held.numel()]
        per_task[extra] += 1
        drawn = []
        for task, count in zip(held.tolist(), per_task.tolist(), strict=True):
            members = (tasks == task).nonzero().squeeze(-1)
            pick = torch.randint(members.numel(), (count,), generator=self._rng)
            drawn.append(members[pick])
        traj_idx = torch.cat(drawn)
        return traj_idx[torch.randperm(traj_idx.numel(), generator=self._rng)]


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
    :func:`load_buffer`). With a :class:`PrioritizedTrajectorySampler`, ``extend`` first sets
    the priority the new steps enter at (``hold_entry_priority``).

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
        if isinstance(self.sampler, PrioritizedTrajectorySampler):
            self.sampler.hold_entry_priority(self.storage)
        return super().extend(data, **kwargs)


def make_replay_buffer(
    capacity: int,
    slice_len: int,
    batch_size: int,
    storage_device: str | torch.device = "cpu",
    traj_key: NestedKey = DEFAULT_TRAJ_KEY,
    scratch_dir: str | None = None,
    num_envs: int = 1,
    priority: PrioritySettings | None = None,
    balance_key: NestedKey | None = None,
    sample_device: str | torch.device | None = None,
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
        priority: None: slices drawn uniformly (TorchRL's ``SliceSampler``); given: drawn by
            priority (:class:`PrioritizedTrajectorySampler`, TD-MPC's replay), the sample
            then also carries ``"priority_weight"`` ``[batch_size, slice_len]``; set the
            priorities with :func:`update_slice_priorities`.
        balance_key: a task key (multi-task: ``"task"``): slices drawn uniformly, the same
            number from each task's trajectories (:class:`TaskBalancedSliceSampler`); not
            with ``priority``.
        sample_device: where samples go (TorchRL's ``DeviceCastTransform``) when it is not
            ``storage_device``: a buffer in host memory feeding a GPU; None: where stored.

    Returns:
        A buffer whose ``sample()`` returns ``batch_size`` slices of ``slice_len``
        consecutive steps with batch_size ``[batch_size, slice_len]``; slices never cross
        trajectories (split by ``traj_key``); ``"index"`` ``[batch_size, slice_len, ndim]``
        holds each step's storage coordinates.

    Raises:
        ValueError: if ``capacity`` < ``slice_len`` x ``num_envs``, or ``slice_len``,
            ``batch_size`` or ``num_envs`` < 1, or both ``priority`` and ``balance_key`` are given.
    """
    if priority is not None and balance_key is not None:
        raise ValueError(
            "make_replay_buffer: priority and balance_key are two samplers; give one (a "
            "prioritised multi-task buffer draws by priority over all tasks)."
        )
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
    if balance_key is not None:
        sampler = TaskBalancedSliceSampler(slice_len, traj_key, balance_key)
    elif priority is None:
        sampler = SliceSampler(
            slice_len=slice_len,
            traj_key=traj_key,
            strict_length=True,
            output_layout="batch_time",
        )
    else:
        sampler = PrioritizedTrajectorySampler(capacity, slice_len, traj_key, priority)
    cast = None
    if sample_device is not None and torch.device(sample_device) != torch.device(storage_device):
        cast = DeviceCastTransform(sample_device)
    return TrajectoryReplayBuffer(
        num_envs=num_envs,
        traj_key=traj_key,
        storage=storage,
        sampler=sampler,
        batch_size=batch_size * slice_len,
        transform=cast,
    )


def update_slice_priorities(
    buffer: TensorDictReplayBuffer, sample: TensorDictBase, priority: torch.Tensor
) -> None:
    """Give each slice of ``sample`` a new priority (the reference: ``priorities[start] =
    priority + eps``; the sampler adds eps).

    Args:
        buffer: a prioritised buffer (``make_replay_buffer(..., priority=PrioritySettings())``).
        sample: a ``[B, T]`` sample of ``buffer``; reads ``"index"`` (its ``[:, 0]``: the
            slice starts).
        priority: ``[B]``, one per slice (e.g. its TD error summed over the slice), >= 0.

    Raises:
        TypeError: if ``buffer`` does not sample by priority.
        ValueError: if ``priority`` is not ``[B]``, or not finite and >= 0.
    """
    if not isinstance(buffer.sampler, PrioritizedSampler):
        raise TypeError(
            f"update_slice_priorities: the buffer's sampler is a {type(buffer.sampler).__name__}, "
            "which has no priorities; build the buffer with make_replay_buffer(..., "
            "priority=PrioritySettings())."
        )
    start = sample.get("index")[:, 0]  # [B, ndim]: the storage coordinates of each start
    if start.shape[-1] == 1:
        start = start[:, 0]  # a 1-d storage's flat indices
    if priority.shape != start.shape[:1]:
        raise ValueError(
            f"update_slice_priorities: priority has shape {list(priority.shape)}, but the "
            f"sample has {start.shape[0]} slices; give one priority per slice ([B])."
        )
    priority = priority.detach()
    bad = int((~torch.isfinite(priority) | (priority < 0)).sum())
    if bad:
        raise ValueError(
            f"update_slice_priorities: priorities must be finite and >= 0 (e.g. absolute TD "
            f"errors), got {bad} of {priority.numel()} that are not."
        )
    buffer.update_priority(start, priority)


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
    cursor after the last: the buffer as it was, a prioritised one's priorities loaded back
    with TorchRL's sampler ``loads``. Loaded into another capacity, a prioritised buffer's
    steps move to other indices and its priorities start afresh: every step enters as into
    an empty buffer (priority 1.0, the reference's first), as do the steps of a buffer saved
    without priorities.

    Args:
        buffer: the buffer to fill.
        path: the folder the buffer was saved to.
    """
    path = Path(path)
    saved = path / "storage" / "storage_metadata.json"
    prioritized = isinstance(buffer.sampler, PrioritizedSampler)
    priorities = path / "sampler" / "sampler_metadata.json"
    # saved with priorities for this capacity (a prioritised sampler's dumps names its own)
    same_priorities = (
        priorities.is_file()
        and json.loads(priorities.read_text())["_max_capacity"] == buffer.storage.max_size
    )
    if saved.is_file():
        shape = TensorDict.load_memmap(path / "storage").shape[: buffer.storage.ndim]
        if shape.numel() == buffer.storage.max_size and (same_priorities or not prioritized):
            buffer.loads(path)
            return
    buffer.empty()
    contents = read_buffer(path)
    if contents is not None:
        keep = buffer.storage.max_size // (contents.shape[0] if contents.ndim > 1 else 1)
        buffer.extend(contents[..., -keep:])
        if prioritized and same_priorities:  # each step at its saved index again
            buffer.sampler.loads(path / "sampler")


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
