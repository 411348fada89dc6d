"""The storage files of a dataset folder: their layout, their size check, opening them
(read-only for a reader) and the per-episode checksum chains of their rows.

``steps/`` is a tensordict memmap folder: its ``meta.json`` (one per nested folder) gives each
key's dtype and shape ``[capacity, ...]``, and each key's rows are one headerless
``<key>.memmap`` file, named with tensordict's percent-encoding of unsafe characters.
"""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import unquote

import torch
from tensordict import TensorDict, TensorDictBase

STEPS_DIR = "steps"
LAYOUT_FILE = "meta.json"  # tensordict's, in every folder of steps/
MEMMAP_SUFFIX = ".memmap"
EPISODE_KEY = "episode"


class DatasetError(ValueError):
    """A dataset folder is missing, incomplete, empty, damaged or does not match the config."""


@dataclass(frozen=True)
class StorageFile:
    """One key's rows on disk.

    Args:
        name: the file's path relative to the dataset folder (``steps/pixels.memmap``), the
            name that messages and checksums use.
        path: the file.
        key: the key of its rows in the steps TensorDict.
        dtype: the dtype of its elements.
        shape: the shape of all its rows, ``[capacity, ...]``.
    """

    name: str
    path: Path
    key: tuple[str, ...]
    dtype: torch.dtype
    shape: tuple[int, ...]

    @property
    def expected_bytes(self) -> int:
        return math.prod(self.shape) * self.dtype.itemsize


def _damaged(folder: Path, what: str) -> DatasetError:
    return DatasetError(
        f"dataset {folder}: {what}. Its files were cut, edited or lost: restore the folder from "
        "a copy, or collect the dataset again into a new folder."
    )


def _dtype(name: object) -> torch.dtype | None:
    dtype = getattr(torch, str(name).removeprefix("torch."), None)
    return dtype if isinstance(dtype, torch.dtype) else None


def _layout_of(folder: Path, directory: Path, prefix: tuple[str, ...]) -> list[StorageFile]:
    """The storage files listed by ``directory/meta.json`` and its nested folders' ones."""
    layout_path = directory / LAYOUT_FILE
    shown = layout_path.relative_to(folder).as_posix()
    try:
        entries = json.loads(layout_path.read_text())
    except FileNotFoundError:
        raise _damaged(folder, f"{shown} (the storage's list of keys) is missing") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise _damaged(folder, f"{shown} is not valid JSON ({err})") from None
    if not isinstance(entries, dict):
        raise _damaged(folder, f"{shown} holds a JSON {type(entries).__name__}, not an object")
    # Decoded name -> entry of this folder: tensordict percent-encodes unsafe key characters.
    names = {unquote(p.name.removesuffix(MEMMAP_SUFFIX)): p for p in directory.iterdir()}
    files = []
    for key, entry in entries.items():
        if not isinstance(entry, dict):
            continue  # the folder's own metadata (shape, device, format version)
        if entry.get("type") is not None:  # a nested TensorDict: its own folder
            files += _layout_of(folder, names.get(key, directory / key), (*prefix, key))
            continue
        dtype, shape = _dtype(entry.get("dtype")), entry.get("shape")
        if dtype is None or not isinstance(shape, list) or entry.get("is_nested"):
            raise _damaged(folder, f"{shown}: key {key!r} has no dtype and shape ({entry})")
        path = names.get(key, directory / f"{key}{MEMMAP_SUFFIX}")
        name = path.relative_to(folder).as_posix()
        files.append(StorageFile(name, path, (*prefix, key), dtype, tuple(shape)))
    return files


def storage_layout(folder: Path) -> list[StorageFile]:
    """The storage files of a dataset folder, as its ``steps/`` metadata lists them.

    Args:
        folder: the dataset folder.

    Returns:
        One entry per key of the steps TensorDict.

    Raises:
        DatasetError: if ``steps/`` or a metadata file in it is missing or unreadable, naming
            the folder and the file.
    """
    steps = folder / STEPS_DIR
    if not steps.is_dir():
        raise _damaged(folder, f"its storage {STEPS_DIR}/ is missing (meta.json is there)")
    files = _layout_of(folder, steps, ())
    if not files:
        raise _damaged(folder, f"{STEPS_DIR}/{LAYOUT_FILE} lists no key")
    return files


def check_storage(folder: Path, capacity: int) -> list[StorageFile]:
    """Check every storage file's length against the dataset's capacity.

    Each key must hold ``capacity`` rows (the metadata's element count) and its file exactly
    ``capacity x row elements x element size`` bytes. Reads only the folder's metadata and the
    files' sizes.

    Args:
        folder: the dataset folder.
        capacity: the rows ``meta.json`` says were allocated.

    Returns:
        The storage files (:func:`storage_layout`).

    Raises:
        DatasetError: naming every file that is missing or whose rows or size differ, with
            the expected and the found value.
    """
    files, problems = storage_layout(folder), []
    for file in files:
        rows = file.shape[0] if file.shape else None
        if rows != capacity:
            problems.append(
                f"{file.name} holds {rows} rows by {STEPS_DIR}/{LAYOUT_FILE}, meta.json's "
                f"capacity is {capacity}"
            )
        elif not file.path.is_file():
            problems.append(f"{file.name} is missing")
        elif (found := file.path.stat().st_size) != file.expected_bytes:
            row = "x".join(map(str, file.shape[1:])) or "1"
            problems.append(
                f"{file.name} is {found} bytes, expected {file.expected_bytes} ({capacity} rows "
                f"of {row} {str(file.dtype).removeprefix('torch.')})"
            )
    if problems:
        raise _damaged(folder, "; ".join(problems))
    return files


def open_steps(
    folder: Path, capacity: int, writable: bool
) -> tuple[list[StorageFile], TensorDictBase]:
    """Map the rows of a dataset folder after :func:`check_storage`.

    Args:
        folder: the dataset folder.
        capacity: the rows ``meta.json`` says were allocated.
        writable: map the files shared (a writer); otherwise copy-on-write, so that nothing
            done to the rows reaches the files.

    Returns:
        The storage files and the memory-mapped rows, batch ``[capacity]``.

    Raises:
        DatasetError: as :func:`check_storage`.
    """
    files = check_storage(folder, capacity)
    return files, TensorDict.load_memmap(folder / STEPS_DIR, mode="r+" if writable else "r")


def _chain(previous: str, rows: torch.Tensor) -> str:
    digest = hashlib.sha1(bytes.fromhex(previous))
    digest.update(rows.contiguous().view(torch.uint8).numpy())
    return digest.hexdigest()


def extend_checksums(
    checksums: Mapping[str, str],
    files: Sequence[StorageFile],
    steps: TensorDictBase,
    start: int,
    stop: int,
) -> dict[str, str]:
    """Extend each file's checksum chain by the rows of one episode.

    A file's checksum after episode ``e`` is ``sha1(checksum after e - 1 + the bytes of e's
    rows)`` (the empty string before the first): an append hashes only its own rows and
    ``meta.json`` keeps one digest per file, where a digest of the whole file would rehash it
    at every append (O(n^2) over a collection).

    Args:
        checksums: file name -> checksum after the previous episode (none: no episode yet).
        files: the storage files.
        steps: the rows of all files.
        start: the episode's first row.
        stop: the row after its last.

    Returns:
        file name -> checksum after this episode.
    """
    return {
        file.name: _chain(checksums.get(file.name, ""), steps.get(file.key)[start:stop])
        for file in files
    }


def verify_checksums(
    checksums: Mapping[str, str],
    files: Sequence[StorageFile],
    steps: TensorDictBase,
    num_steps: int,
) -> list[str]:
    """Recompute each file's checksum chain over the finished episodes and compare.

    The episode boundaries come from the ``episode`` file, checked first: when it does not
    match, the other files cannot be checked.

    Args:
        checksums: file name -> checksum after the last finished episode (``meta.json``).
        files: the storage files.
        steps: the rows of all files.
        num_steps: the rows of the finished episodes.

    Returns:
        One line per file that does not match (empty when all do).
    """
    by_name = {file.name: file for file in files}
    extra = sorted(set(checksums) - set(by_name))
    unlisted = sorted(set(by_name) - set(checksums))
    problems = [f"{name}: a checksum for a file the storage does not have" for name in extra]
    problems += [f"{name}: no checksum in meta.json" for name in unlisted]
    episode_files = [file for file in files if file.key == (EPISODE_KEY,)]
    if problems or not episode_files:
        return problems or [f"no {EPISODE_KEY!r} file to find the episodes' rows by"]
    lengths = torch.unique_consecutive(steps.get(EPISODE_KEY)[:num_steps], return_counts=True)[1]
    bounds = [0, *lengths.cumsum(0).tolist()]
    # The episode file first: the others are chained over its episode boundaries.
    for file in sorted(files, key=lambda f: f.key != (EPISODE_KEY,)):
        rows, digest = steps.get(file.key), ""
        for start, stop in zip(bounds[:-1], bounds[1:], strict=True):
            digest = _chain(digest, rows[start:stop])
        if digest != checksums[file.name]:
            problems.append(f"{file.name}: checksum mismatch over rows [0, {num_steps})")
            if file.key == (EPISODE_KEY,):
                problems.append("the other files cannot be checked without its episode rows")
                break
    return problems
