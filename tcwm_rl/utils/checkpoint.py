"""Reading a run's checkpoints: ``<run>/checkpoint-<n>/``, ``torchrl.checkpoint`` folders
(``manifest.json`` and one folder per component) that ``tcwm_rl.loops.RunCheckpoint``
writes, with a check of their format, of the ``meta`` fields that identify a run, and of the
size and SHA-256 of every file against the ``digests.json`` written with each
(:func:`write_digests`)."""

from __future__ import annotations

import hashlib
import json
import warnings
from pathlib import Path
from typing import Any

from torchrl.checkpoint import Checkpoint, JSONCheckpointAdapter, StateDictCheckpointAdapter
from torchrl.checkpoint import CheckpointError as TorchRLCheckpointError

# 3: torchrl.checkpoint folders checkpoint-<n>/, the format and meta in the manifest's metadata
# (2: one torch.save file, checkpoint.pt)
CHECKPOINT_FORMAT = 3
CHECKPOINT_PREFIX = "checkpoint"  # <run>/checkpoint-<n>: n counts the run folder's saves
# Beside manifest.json: the size and SHA-256 of every other file of the checkpoint, the
# manifest included (TorchRL's manifest lists the files but records no digest). The
# manifest's metadata names the algorithm under "digests"; a checkpoint written before
# digests has neither and loads unchecked.
DIGESTS_FILE = "digests.json"
DIGEST_ALGORITHM = "sha256"

# Components a reader gets without the live object (state dicts, JSON values); the others
# (a replay buffer's dumps) come as the folder holding their files.
_READABLE = {StateDictCheckpointAdapter.adapter_id, JSONCheckpointAdapter.adapter_id}


class CheckpointError(TorchRLCheckpointError):
    """A checkpoint is missing, unreadable, damaged or belongs to another configuration."""


def list_checkpoints(run_dir: str | Path) -> list[Path]:
    """The checkpoint folders of a run folder, oldest first.

    Every ``checkpoint-<n>`` folder, ordered by ``n`` (whether its files are whole or not:
    TorchRL's ``resolve_checkpoint_path`` skips a folder whose manifest does not read, which
    would resume from an older checkpoint without a word).

    Args:
        run_dir: the run folder.

    Returns:
        The folders, by ascending ``n``; empty when there are none.
    """
    numbered = []
    for path in Path(run_dir).glob(f"{CHECKPOINT_PREFIX}-*"):
        number = path.name[len(CHECKPOINT_PREFIX) + 1 :]
        if number.isdigit() and path.is_dir():
            numbered.append((int(number), path))
    return [path for _, path in sorted(numbered)]


def find_checkpoint(path: str | Path) -> Path:
    """Find the newest checkpoint of a run folder.

    ``path`` itself is the answer when it is a checkpoint folder.

    Args:
        path: the run folder, or a checkpoint folder.

    Returns:
        The newest checkpoint of the run folder ``path`` (``path`` itself when it is a
        checkpoint folder).

    Raises:
        CheckpointError: if there is none.
    """
    path = Path(path)
    if (path / "manifest.json").is_file():
        return path
    if found := list_checkpoints(path):
        return found[-1]
    old = " (its checkpoint.pt is an earlier version's single-file checkpoint, which this version does not read)"
    raise CheckpointError(
        f"resume: no checkpoint at '{path}' (a folder {CHECKPOINT_PREFIX}-<n>/)"
        f"{old if (path / 'checkpoint.pt').is_file() else ''}. Start without resume=true, or "
        "point output_dir at the folder of the run to continue."
    )


def _sha256(path: Path) -> str:
    """The hex SHA-256 of the file ``path``."""
    with path.open("rb") as f:
        return hashlib.file_digest(f, DIGEST_ALGORITHM).hexdigest()


def _listing_digest(files: dict[str, Any]) -> str:
    """The SHA-256 of a ``digests.json`` listing (canonical JSON): a damaged listing is named
    as such, not as a mismatch of the file whose digest it garbled."""
    return hashlib.sha256(json.dumps(files, sort_keys=True).encode()).hexdigest()


def write_digests(folder: str | Path) -> None:
    """Write ``digests.json`` into a checkpoint folder that is not published yet.

    The size and SHA-256 of every file under ``folder`` (``manifest.json`` included), by path
    relative to it, and the SHA-256 of that listing. Written plainly: the folder is published
    afterwards in one rename, so a kill leaves no checkpoint without its digests.

    Args:
        folder: the checkpoint folder, as ``Checkpoint.save`` wrote it.
    """
    folder = Path(folder)
    files = {
        file.relative_to(folder).as_posix(): {"bytes": file.stat().st_size, "sha256": _sha256(file)}
        for file in sorted(folder.rglob("*"))
        if file.is_file() and file.name != DIGESTS_FILE
    }
    payload = {"algorithm": DIGEST_ALGORITHM, "files": files, "listing": _listing_digest(files)}
    (folder / DIGESTS_FILE).write_text(json.dumps(payload, indent=1) + "\n")


def _read_metadata(path: Path) -> dict[str, Any]:
    """The manifest's metadata; ``CheckpointError`` when it cannot be read."""
    try:
        return Checkpoint.manifest(path)["metadata"]
    except (TorchRLCheckpointError, OSError, ValueError, KeyError, TypeError) as err:
        raise CheckpointError(f"its manifest.json cannot be read ({err})") from err


def _read_digests(path: Path) -> dict[str, tuple[int, str]]:
    """The ``(bytes, sha256)`` of each file ``digests.json`` lists; ``CheckpointError`` when it
    is missing or damaged."""
    digests = path / DIGESTS_FILE
    if not digests.is_file():
        raise CheckpointError(
            f"file '{DIGESTS_FILE}' is missing (its manifest says it was written)"
        )
    try:
        listed = json.loads(digests.read_text())
        files = listed["files"]
        if listed["algorithm"] != DIGEST_ALGORITHM or listed["listing"] != _listing_digest(files):
            raise ValueError(f"its listing does not match its {DIGEST_ALGORITHM} digest")
        return {name: (int(r["bytes"]), str(r[DIGEST_ALGORITHM])) for name, r in files.items()}
    except (OSError, ValueError, KeyError, TypeError, AttributeError) as err:
        message = f"file '{DIGESTS_FILE}' cannot be read ({type(err).__name__}: {err})"
        raise CheckpointError(message) from err


def _damage(path: Path) -> str | None:
    """What is damaged in the checkpoint ``path``, or None when every file checks out.

    Sizes first (a missing or truncated file, without reading any), then the digests. A
    checkpoint written before digests (neither ``digests.json`` nor ``digests`` in its
    metadata) checks out with a warning.
    """
    try:
        metadata = _read_metadata(path)
        if "digests" not in metadata and not (path / DIGESTS_FILE).exists():
            warnings.warn(
                f"checkpoint '{path}' was written without file digests (before they were "
                "added); its files are loaded unchecked.",
                stacklevel=3,
            )
            return None
        expected = _read_digests(path)
    except CheckpointError as err:
        return str(err)
    for name, (size, _) in expected.items():
        file = path / name
        if not file.is_file():
            return f"file '{name}' is missing ({size} bytes were written)"
        if (found := file.stat().st_size) != size:
            return (
                f"file '{name}' has {found} bytes, {size} were written (truncated or overwritten)"
            )
    for name, (_, digest) in expected.items():
        if _sha256(path / name) != digest:
            return f"file '{name}' does not match the SHA-256 digest written with it (its bytes changed)"
    return None


# Meta fields added after checkpoints without them were written, and the value such a checkpoint
# is read with: the tdmpc recipe ran TD-MPC2 alone before its method group existed.
ABSENT_META = {"method": "tdmpc2", "env_workers": 1}


def _mismatch(path: Path, metadata: dict[str, Any], expected_meta: dict[str, Any]) -> str | None:
    """Why the checkpoint ``path`` with ``metadata`` is not one this run reads, or None (a field
    the checkpoint lacks read as its ``ABSENT_META`` value)."""
    if metadata.get("format") != CHECKPOINT_FORMAT:
        return (
            f"resume: checkpoint '{path}' has format {metadata.get('format')!r}; this version "
            f"reads format {CHECKPOINT_FORMAT}."
        )
    for field, expected in expected_meta.items():
        found = metadata.get("meta", {}).get(field, ABSENT_META.get(field))
        if found != expected:
            return (
                f"resume: checkpoint '{path}' was written with {field}={found!r} but this run "
                f"has {field}={expected!r}; use the same {field} or another output_dir."
            )
    return None


def _previous(path: Path, expected_meta: dict[str, Any]) -> str:
    """What to do about the damaged checkpoint ``path``: the newest older checkpoint beside it
    that checks out, and how to continue from it."""
    siblings = list_checkpoints(path.parent)
    for older in reversed(siblings[: siblings.index(path)] if path in siblings else []):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # a checkpoint without digests: said when loaded
            if _damage(older) is not None:
                continue
        metadata = _read_metadata(older)
        if _mismatch(older, metadata, expected_meta) is None:
            aside = path.with_name(f"damaged-{path.name}")
            return (
                f"The previous checkpoint '{older}' (step {metadata.get('step')}) checks out: to "
                f"continue from it, move this one aside (mv '{path}' '{aside}') and run the same "
                "command again."
            )
    return (
        f"No older checkpoint in '{path.parent}' checks out: start a new run (without "
        "resume=true, or in another output_dir)."
    )


def check_checkpoint(path: str | Path, expected_meta: dict[str, Any]) -> Path:
    """Find the newest checkpoint and check its files, its format and its ``meta`` fields.

    ``find_checkpoint(path)``: each file's size and SHA-256 against ``digests.json`` (none
    read before all sizes check out), then this version's format and ``expected_meta``.
    Reads only: a damaged checkpoint stays as it is, the error says which older one checks
    out and how to continue from it.

    Args:
        path: the run folder, or a checkpoint folder.
        expected_meta: the ``meta`` fields (env, obs type, model size, ...) the checkpoint must
            have.

    Returns:
        The checkpoint folder.

    Raises:
        CheckpointError: if it cannot be read or a file is missing, truncated or changed (the
            message names the file and the previous checkpoint that checks out), if its
            format differs, or if a ``meta`` field differs from ``expected_meta`` (the
            message names the field and both values).
    """
    path = find_checkpoint(path)
    if (damage := _damage(path)) is not None:
        raise CheckpointError(
            f"checkpoint '{path}' is damaged: {damage}. {_previous(path, expected_meta)}"
        )
    if (mismatch := _mismatch(path, _read_metadata(path), expected_meta)) is not None:
        raise CheckpointError(mismatch)
    return path


def load_checkpoint(path: str | Path, expected_meta: dict[str, Any]) -> dict[str, Any]:
    """Read the components of a checked checkpoint, without live objects.

    The checkpoint is ``check_checkpoint(path, expected_meta)``.

    Args:
        path: the run folder, or a checkpoint folder.
        expected_meta: the ``meta`` fields the checkpoint must have.

    Returns:
        The components by name: state dicts and JSON values as saved (tensors on the CPU),
        and a component saved through its own files (the replay buffer:
        ``tcwm_rl.data.read_buffer``) as the folder holding them.

    Raises:
        CheckpointError: as :func:`check_checkpoint`.
    """
    path = check_checkpoint(path, expected_meta)
    state: dict[str, Any] = {}
    for name, record in Checkpoint.manifest(path)["components"].items():
        if record["adapter"] in _READABLE:
            state[name] = Checkpoint.read_component(path, name, map_location="cpu")
        else:
            state[name] = path / record["path"]
    return state
