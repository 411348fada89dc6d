"""Offline trajectory datasets on disk: one memory-mapped TensorDict of model steps plus a
``meta.json``, written episode by episode so that a killed collection loses nothing and
never leaves a folder that loads as complete.

Layout of a dataset folder::

    meta.json      env, image size, frame skip, action bounds, policy, seed, counts, version,
                   checksums of the finished episodes' rows (one chain per storage file)
    steps/         tensordict memmap, batch [capacity]; rows [0, num_steps) are valid

Every load checks the storage files' sizes against ``meta.json`` and maps them read-only
(copy-on-write), so a load never changes the folder; ``verify_dataset`` (``tcwm-collect
verify DIR``) or ``load_dataset(..., verify_checksums=True)`` also recompute the checksums.

One row is one *model step*: ``pixels`` uint8 ``[3, H, W]`` (the frame at the block start),
``proprio`` float32 ``[P]``, ``state`` float32 ``[S]`` (what the env resets to), ``action``
float32 ``[frame_skip * A]`` (the block of env actions taken from that frame,
concatenated), ``episode`` int64 and ``step`` int64 (model step within its episode).
"""

from __future__ import annotations

import json
import types
import warnings
from collections.abc import Callable
from dataclasses import MISSING, asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Any, Union, get_args, get_origin, get_type_hints

import torch
from tensordict import TensorDictBase
from torchrl.data import TensorDictReplayBuffer, TensorStorage
from torchrl.data.replay_buffers import SliceSampler

from tcwm_rl.data.storage import (
    EPISODE_KEY,
    STEPS_DIR,
    DatasetError,
    StorageFile,
    extend_checksums,
    open_steps,
    storage_layout,
    verify_checksums,
)
from tcwm_rl.utils import write_json_atomic

FORMAT_VERSION = 1
META_FILE = "meta.json"
# Metadata fields a consumer may pin (``load_dataset(expect=...)``).
CHECKED_FIELDS = ("env", "image_size", "frame_skip", "format_version")
ENV_OPTIONS = "env_options"  # the meta.extra field of the env constructor's options, when any
# Counts of meta.json that cannot be negative.
COUNT_FIELDS = ("capacity", "num_episodes", "num_steps", "target_episodes")


@dataclass
class DatasetMeta:
    """What ``meta.json`` holds.

    ``num_episodes``/``num_steps`` count what is on disk; ``target_episodes`` is what the
    collection was asked for (complete when equal). ``checksums`` maps each storage file
    (``steps/pixels.memmap``) to the checksum chain of its finished episodes' rows
    (``tcwm_rl.data.storage.extend_checksums``); None for a dataset written before checksums
    were kept, which loads as before and verifies as "no checksums".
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
    checksums: dict[str, str] | None = None

    @property
    def complete(self) -> bool:
        return self.num_episodes >= self.target_episodes


# JSON value types that a field's annotation accepts (a float field takes an integer too).
_JSON_TYPES: dict[type, tuple[type, ...]] = {
    int: (int,),
    float: (int, float),
    str: (str,),
    dict: (dict,),
}


def _matches(value: Any, hint: Any) -> bool:
    """Whether a JSON value fits a field's annotation (``int``, ``dict[str, str] | None``...)."""
    if hint is type(None):
        return value is None
    if get_origin(hint) in (Union, types.UnionType):
        return any(_matches(value, arg) for arg in get_args(hint))
    base = get_origin(hint) or hint
    if isinstance(value, bool) or not isinstance(value, _JSON_TYPES[base]):
        return False
    args = get_args(hint)
    return (
        base is not dict
        or not args
        or args[1] is Any
        or all(_matches(item, args[1]) for item in value.values())
    )


def _check_fields(payload: dict[str, Any], path: Path) -> None:
    """Check that a ``meta.json`` payload holds every field of ``DatasetMeta``, typed.

    Args:
        payload: the parsed ``meta.json``.
        path: the dataset folder, for the messages.

    Raises:
        DatasetError: naming the folder, the field, the value found and what is valid.
    """
    where = f"dataset {path}: {META_FILE}"
    known, hints = {f.name: f for f in fields(DatasetMeta)}, get_type_hints(DatasetMeta)
    unknown = sorted(set(payload) - set(known))
    if unknown:
        raise DatasetError(f"{where} has unknown field(s) {unknown}; its fields are {list(known)}.")
    for name, spec in known.items():
        if name not in payload:
            if spec.default is MISSING and spec.default_factory is MISSING:
                raise DatasetError(
                    f"{where} lacks the field {name!r} (the file was cut or edited); restore "
                    "it from a copy or collect the dataset again."
                )
        elif not _matches(payload[name], hints[name]):
            hint = hints[name]
            hint = hint.__name__ if isinstance(hint, type) else str(hint).replace("typing.", "")
            raise DatasetError(
                f"{where}: field {name!r} is {payload[name]!r} "
                f"({type(payload[name]).__name__}), expected {hint}."
            )
    for name in COUNT_FIELDS:
        if payload.get(name, 0) < 0:
            raise DatasetError(f"{where}: field {name!r} is {payload[name]}, expected >= 0.")
    if payload.get("num_steps", 0) > payload["capacity"]:
        raise DatasetError(
            f"{where}: num_steps={payload['num_steps']} exceeds capacity={payload['capacity']}."
        )


def read_meta(path: str | Path) -> DatasetMeta:
    """Read the metadata of a dataset folder.

    Args:
        path: the dataset folder.

    Returns:
        The metadata of the dataset folder ``path``.

    Raises:
        DatasetError: if it is not one (no ``meta.json``), ``meta.json`` is not valid JSON,
            lacks a field or has one of the wrong type (naming the folder and the field), or
            its format version is not the one this code reads.
    """
    meta_path = Path(path) / META_FILE
    if not meta_path.is_file():
        raise DatasetError(
            f"{path} is not a dataset folder: {META_FILE} is missing (make one with "
            "`python recipes/collect.py env=<env> episodes=<N> out=<DIR>`)."
        )
    try:
        payload = json.loads(meta_path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise DatasetError(
            f"dataset {path}: {META_FILE} is not valid JSON ({err}); it was cut or edited: "
            "restore it from a copy or collect the dataset again."
        ) from None
    if not isinstance(payload, dict):
        raise DatasetError(
            f"dataset {path}: {META_FILE} holds a JSON {type(payload).__name__}, not an object "
            "of the dataset's fields; restore it from a copy or collect the dataset again."
        )
    version = payload.get("format_version")
    if version != FORMAT_VERSION:
        raise DatasetError(
            f"dataset {path}: format_version is {version}, this code reads {FORMAT_VERSION}; "
            "collect it again with recipes/collect.py."
        )
    _check_fields(payload, Path(path))
    return DatasetMeta(**payload)


class DatasetWriter:
    """Appends whole episodes to a dataset folder; creates it or resumes it.

    ``DatasetWriter.create(path, meta, example_row)`` allocates ``meta.capacity`` rows
    shaped like ``example_row`` (a TensorDict with batch ``[]``); ``DatasetWriter.resume(path)``
    reopens one after checking its files' sizes. ``append(episode)`` writes the rows first and
    then ``meta.json`` (atomically, with the counts and the files' checksums extended by the
    episode), so the metadata never counts a row that is not on disk.

    Args:
        path: the dataset folder.
        meta: the dataset's metadata.
        steps: the memory-mapped rows, batch ``[capacity]``.
    """

    def __init__(self, path: Path, meta: DatasetMeta, steps: TensorDictBase) -> None:
        self.path, self.meta, self.steps = path, meta, steps
        self.files = storage_layout(path)

    @classmethod
    def create(
        cls, path: str | Path, meta: DatasetMeta, example_row: TensorDictBase
    ) -> DatasetWriter:
        """Allocate a new dataset folder and write its ``meta.json`` (no episode yet).

        Args:
            path: the new dataset folder.
            meta: the dataset's metadata (its checksums start empty).
            example_row: a row (batch ``[]``) the rows are shaped like.

        Returns:
            A writer on the new folder.

        Raises:
            DatasetError: if ``path`` already holds a dataset.
        """
        path = Path(path)
        if (path / META_FILE).exists():
            raise DatasetError(f"{path} already holds a dataset; resume it or pick another folder.")
        path.mkdir(parents=True, exist_ok=True)
        steps = example_row.expand(meta.capacity).memmap_like(prefix=path / STEPS_DIR)
        writer = cls(path, replace(meta, checksums={}), steps)
        writer.meta.checksums = {file.name: "" for file in writer.files}  # chains of no episode
        writer._save_meta()
        return writer

    @classmethod
    def resume(cls, path: str | Path) -> DatasetWriter:
        """Reopen a dataset folder to append to it.

        Args:
            path: the dataset folder.

        Returns:
            A writer on it. A dataset written before checksums were kept stays without them.

        Raises:
            DatasetError: as :func:`read_meta`, or if a storage file is missing or its size
                differs from ``meta.json``'s (:func:`tcwm_rl.data.storage.check_storage`);
                nothing is written then.
        """
        path = Path(path)
        meta = read_meta(path)
        return cls(path, meta, open_steps(path, meta.capacity, writable=True)[1])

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
        if self.meta.checksums is not None:
            # hashed as read back from the mapped files, i.e. what the files now hold
            self.meta.checksums = extend_checksums(
                self.meta.checksums, self.files, self.steps, start, start + n
            )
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


def _check_episode_count(dataset: OfflineDataset, path: str | Path) -> None:
    """Check that the ``episode`` column's runs count the episodes ``meta.json`` counts."""
    found, meta = len(dataset.episode_lengths), dataset.meta
    if found != meta.num_episodes:
        raise DatasetError(
            f"dataset {path}: {STEPS_DIR}/{EPISODE_KEY}.memmap holds {found} episodes in its "
            f"first {meta.num_steps} rows, meta.json counts {meta.num_episodes}. Its files "
            "were edited or damaged: restore the folder from a copy or collect it again."
        )


def _verify(
    path: str | Path, meta: DatasetMeta, files: list[StorageFile], steps: TensorDictBase
) -> bool:
    """Recompute the finished rows' checksums; False when the dataset has none.

    Raises:
        DatasetError: naming each file whose rows do not match its checksum.
    """
    if meta.checksums is None:
        return False
    problems = verify_checksums(meta.checksums, files, steps, meta.num_steps)
    if problems:
        raise DatasetError(
            f"dataset {path}: the finished rows ({meta.num_episodes} episodes) do not match "
            f"meta.json's checksums: {'; '.join(problems)}. Restore the folder from a copy or "
            "collect the dataset again."
        )
    return True


def verify_dataset(path: str | Path) -> str:
    """Check a dataset folder whole: metadata, storage sizes, episode count and checksums.

    Works on an incomplete dataset too (its finished episodes). Reads the files, writes
    nothing.

    Args:
        path: the dataset folder.

    Returns:
        A one-line report: the checksums matched, or the dataset has "no checksums" (written
        before they were kept; the other checks passed).

    Raises:
        DatasetError: as :func:`read_meta` and ``check_storage``, if the ``episode`` column
            counts other episodes than ``meta.json``, or naming each file whose rows do not
            match its checksum.
    """
    meta = read_meta(path)
    files, steps = open_steps(Path(path), meta.capacity, writable=False)
    if not _verify(path, meta, files, steps):
        _check_episode_count(OfflineDataset(steps[: meta.num_steps], meta), path)
        return (
            f"dataset {path}: no checksums (written before they were kept); metadata, file "
            f"sizes and episode count OK, {meta.num_episodes} episodes."
        )
    return (
        f"dataset {path}: checksums OK for {len(files)} files, {meta.num_episodes} of "
        f"{meta.target_episodes} episodes ({meta.num_steps} rows)."
    )


def load_dataset(
    path: str | Path,
    expect: dict[str, Any] | None = None,
    min_episode_steps: int = 1,
    verify_checksums: bool = False,
) -> OfflineDataset:
    """Open the dataset folder ``path``.

    Always checks the storage files' sizes against ``meta.json`` and maps them copy-on-write,
    so that loading never writes to the folder; the checksums (which read every file) only
    when asked.

    Args:
        path: the dataset folder.
        expect: metadata fields to pin (any of ``CHECKED_FIELDS``, e.g. ``{"env": "tworoom",
            "image_size": 64, "frame_skip": 5}``).
        min_episode_steps: the fewest model steps an episode must have (e.g. the training
            window or the goal offset).
        verify_checksums: also recompute every file's checksums (:func:`verify_dataset`); a
            dataset without them loads with a warning.

    Returns:
        The loaded dataset: its valid rows, memory-mapped, and its metadata.

    Raises:
        DatasetError: if a pinned field mismatches (naming the field and both values), the
            dataset is incomplete (collection killed), empty, or too short (episodes of
            fewer than ``min_episode_steps`` model steps), ``meta.json`` is unreadable or
            lacks a field, a storage file is missing or of another size than ``meta.json``
            says (naming the file, the expected and the found size), the ``episode`` column
            counts other episodes, or (``verify_checksums``) a file's checksum mismatches.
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
    files, steps = open_steps(Path(path), meta.capacity, writable=False)
    if verify_checksums and not _verify(path, meta, files, steps):
        warnings.warn(
            f"dataset {path} has no checksums (written before they were kept): only its "
            "file sizes and episode count were checked.",
            stacklevel=2,
        )
    dataset = OfflineDataset(steps=steps[: meta.num_steps], meta=meta)
    _check_episode_count(dataset, path)
    return dataset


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
