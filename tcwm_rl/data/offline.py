"""Offline trajectory datasets on disk: one memory-mapped TensorDict of model steps plus a
``meta.json``, written episode by episode so that a killed collection loses nothing and
never leaves a folder that loads as complete.

Layout of a dataset folder::

    meta.json      env, image size, frame skip, action bounds, policy, seed, counts, version
    steps/         tensordict memmap, batch [capacity]; rows [0, num_steps) are valid

One row is one *model step*: ``pixels`` uint8 ``[3, H, W]`` (the frame at the block start),
``proprio`` float32 ``[P]``, ``state`` float32 ``[S]`` (what the env resets to), ``action``
float32 ``[frame_skip * A]`` (the block of env actions taken from that frame,
concatenated), ``episode`` int64 and ``step`` int64 (model step within its episode).
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import TensorDictReplayBuffer, TensorStorage
from torchrl.data.replay_buffers import SliceSampler

from tcwm_rl.utils import write_json_atomic

FORMAT_VERSION = 1
META_FILE = "meta.json"
STEPS_DIR = "steps"
EPISODE_KEY = "episode"
# Metadata fields a consumer may pin (``load_dataset(expect=...)``).
CHECKED_FIELDS = ("env", "image_size", "frame_skip", "format_version")
ENV_OPTIONS = "env_options"  # the meta.extra field of the env constructor's options, when any


class DatasetError(ValueError):
    """A dataset folder is missing, incomplete, empty or does not match the config."""


@dataclass
class DatasetMeta:
    """What ``meta.json`` holds.

    ``num_episodes``/``num_steps`` count what is on disk; ``target_episodes`` is what the
    collection was asked for (complete when equal).
    """

    env: str
    image_size: int
    frame_skip: int
    action_dim: int  # per env step; a stored action block has frame_skip * action_dim
    action_low: float
    action_high: float
    episode_steps: int  # model steps per episode (the shortest one's where lengths differ)
    policy: str
    seed: int
    target_episodes: int
    capacity: int  # rows allocated in steps/
    num_episodes: int = 0
    num_steps: int = 0
    format_version: int = FORMAT_VERSION
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def complete(self) -> bool:
        return self.num_episodes >= self.target_episodes


def read_meta(path: str | Path) -> DatasetMeta:
    """Read the metadata of a dataset folder.

    Args:
        path: the dataset folder.

    Returns:
        The metadata of the dataset folder ``path``.

    Raises:
        DatasetError: if it is not one (no ``meta.json``) or its format version is not the
            one this code reads.
    """
    meta_path = Path(path) / META_FILE
    if not meta_path.is_file():
        raise DatasetError(
            f"{path} is not a dataset folder: {META_FILE} is missing (make one with "
            "`python recipes/collect.py env=<env> episodes=<N> out=<DIR>`)."
        )
    payload = json.loads(meta_path.read_text())
    version = payload.get("format_version")
    if version != FORMAT_VERSION:
        raise DatasetError(
            f"dataset {path}: format_version is {version}, this code reads {FORMAT_VERSION}; "
            "collect it again with recipes/collect.py."
        )
    return DatasetMeta(**payload)


class DatasetWriter:
    """Appends whole episodes to a dataset folder; creates it or resumes it.

    ``DatasetWriter.create(path, meta, example_row)`` allocates ``meta.capacity`` rows
    shaped like ``example_row`` (a TensorDict with batch ``[]``); ``DatasetWriter.resume(path)``
    reopens one. ``append(episode)`` writes the rows first and then ``meta.json``
    (atomically), so the metadata never counts a row that is not on disk.

    Args:
        path: the dataset folder.
        meta: the dataset's metadata.
        steps: the memory-mapped rows, batch ``[capacity]``.
    """

    def __init__(self, path: Path, meta: DatasetMeta, steps: TensorDictBase) -> None:
        self.path, self.meta, self.steps = path, meta, steps

    @classmethod
    def create(
        cls, path: str | Path, meta: DatasetMeta, example_row: TensorDictBase
    ) -> DatasetWriter:
        path = Path(path)
        if (path / META_FILE).exists():
            raise DatasetError(f"{path} already holds a dataset; resume it or pick another folder.")
        path.mkdir(parents=True, exist_ok=True)
        steps = example_row.expand(meta.capacity).memmap_like(prefix=path / STEPS_DIR)
        writer = cls(path, meta, steps)
        writer._save_meta()
        return writer

    @classmethod
    def resume(cls, path: str | Path) -> DatasetWriter:
        path = Path(path)
        meta = read_meta(path)
        return cls(path, meta, TensorDict.load_memmap(path / STEPS_DIR))

    def append(self, episode: TensorDictBase) -> None:
        """Write one episode, then ``meta.json``.

        Args:
            episode: the episode's rows (batch ``[L]``); its ``episode`` ids must be
                ``num_episodes``.

        Raises:
            DatasetError: if the episode does not fit in the capacity left.
        """
        n, start = episode.shape[0], self.meta.num_steps
        if start + n > self.meta.capacity:
            raise DatasetError(
                f"dataset {self.path}: capacity {self.meta.capacity} rows is full "
                f"({start} used, episode of {n}); collect into a new folder."
            )
        self.steps[start : start + n] = episode
        self.meta.num_steps += n
        self.meta.num_episodes += 1
        self._save_meta()

    def _save_meta(self) -> None:
        write_json_atomic(self.path / META_FILE, asdict(self.meta))


@dataclass
class OfflineDataset:
    """A loaded dataset: ``steps`` (the valid rows, memory-mapped) and its ``meta``."""

    steps: TensorDictBase
    meta: DatasetMeta

    def __post_init__(self) -> None:
        # Each episode's rows, from the ``episode`` column: episodes may differ in length
        # (an imported dataset's do), and rows are written episode after episode.
        self.episode_lengths = torch.unique_consecutive(
            self.steps[EPISODE_KEY], return_counts=True
        )[1]
        self.episode_starts = self.episode_lengths.cumsum(0) - self.episode_lengths

    def episode_ids(self) -> torch.Tensor:
        return torch.arange(self.meta.num_episodes)

    def episode(self, index: int) -> TensorDictBase:
        """The rows of one episode.

        Args:
            index: the episode id.

        Returns:
            The rows of episode ``index`` in order.
        """
        start = int(self.episode_starts[index])
        return self.steps[start : start + int(self.episode_lengths[index])]

    def split(self, holdout_fraction: float) -> tuple[torch.Tensor, torch.Tensor]:
        """Split the episode ids into training and held-out ones.

        The last ``holdout_fraction`` of the episodes are held out (collection order is
        random, so this is a random split).

        Args:
            holdout_fraction: the fraction of episodes held out, in [0, 1).

        Returns:
            (train, held-out) episode ids.

        Raises:
            DatasetError: if ``holdout_fraction`` is not in [0, 1) or leaves no training
                episode.
        """
        if not 0.0 <= holdout_fraction < 1.0:
            raise DatasetError(f"holdout_fraction must be in [0, 1), got {holdout_fraction}.")
        ids = self.episode_ids()
        num_held = int(round(holdout_fraction * len(ids)))
        if len(ids) - num_held < 1:
            raise DatasetError(f"holdout_fraction={holdout_fraction} leaves no training episode.")
        return ids[: len(ids) - num_held], ids[len(ids) - num_held :]

    def row_index(self, episodes: torch.Tensor) -> torch.Tensor:
        """Row numbers of the given episode ids, in order.

        Args:
            episodes: the episode ids.

        Returns:
            The row numbers.
        """
        lengths = self.episode_lengths[episodes]
        # Output position j of episode e's rows holds row start[e] + (j - where e's rows begin).
        begins = lengths.cumsum(0) - lengths
        shift = (self.episode_starts[episodes] - begins).repeat_interleave(lengths)
        return shift + torch.arange(int(lengths.sum()))

    def rows_of(self, episodes: torch.Tensor) -> TensorDictBase:
        """The rows of the given episode ids.

        Args:
            episodes: the episode ids.

        Returns:
            The rows, in order.
        """
        return self.steps[self.row_index(episodes)]


def load_dataset(
    path: str | Path, expect: dict[str, Any] | None = None, min_episode_steps: int = 1
) -> OfflineDataset:
    """Open the dataset folder ``path``.

    Args:
        path: the dataset folder.
        expect: metadata fields to pin (any of ``CHECKED_FIELDS``, e.g. ``{"env": "tworoom",
            "image_size": 64, "frame_skip": 5}``).
        min_episode_steps: the fewest model steps an episode must have (e.g. the training
            window or the goal offset).

    Returns:
        The loaded dataset: its valid rows, memory-mapped, and its metadata.

    Raises:
        DatasetError: if a pinned field mismatches (naming the field and both values), or
            the dataset is incomplete (collection killed), empty, or too short (episodes of
            fewer than ``min_episode_steps`` model steps).
    """
    meta = read_meta(path)
    for key, wanted in (expect or {}).items():
        if key not in CHECKED_FIELDS:
            raise DatasetError(f"load_dataset: cannot check {key!r}; checkable: {CHECKED_FIELDS}.")
        have = getattr(meta, key)
        if have != wanted:
            raise DatasetError(
                f"dataset {path} has {key}={have!r} but the config asks for {key}={wanted!r}; "
                "collect a matching dataset or change the config."
            )
    if meta.num_episodes == 0:
        raise DatasetError(f"dataset {path} is empty (0 episodes).")
    if not meta.complete:
        raise DatasetError(
            f"dataset {path} is incomplete: {meta.num_episodes} of {meta.target_episodes} "
            "episodes (its collection was stopped); run the same collect command again to "
            "resume it."
        )
    if meta.episode_steps < min_episode_steps:
        raise DatasetError(
            f"dataset {path}: episodes have {meta.episode_steps} model steps, fewer than the "
            f"{min_episode_steps} the training window / goal offset needs."
        )
    steps = TensorDict.load_memmap(Path(path) / STEPS_DIR)[: meta.num_steps]
    return OfflineDataset(steps=steps, meta=meta)


def make_window_buffer(
    rows: TensorDictBase,
    window: int,
    batch_size: int,
    transform: Callable[[TensorDictBase], TensorDictBase] | None = None,
) -> TensorDictReplayBuffer:
    """A replay buffer over ``rows`` that samples windows of consecutive model steps.

    Args:
        rows: the dataset rows.
        window: the model steps per window.
        batch_size: the windows per sample.
        transform: applied to each sample when given (e.g. an ``ActionNormalizer``, which
            z-scores ``action``; the stored rows stay raw).

    Returns:
        A buffer whose ``sample()`` gives ``[batch_size, window]`` windows of consecutive
        model steps of one episode (TorchRL ``SliceSampler`` on ``episode``).
    """
    sampler = SliceSampler(
        slice_len=window, traj_key=EPISODE_KEY, strict_length=True, output_layout="batch_time"
    )
    return TensorDictReplayBuffer(
        storage=TensorStorage(rows),
        sampler=sampler,
        batch_size=batch_size * window,
        transform=transform,
    )
