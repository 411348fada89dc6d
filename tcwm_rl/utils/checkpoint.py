"""Reading a run's checkpoints: ``<run>/checkpoint-<n>/``, ``torchrl.checkpoint`` folders
(``manifest.json`` and one folder per component) that ``tcwm_rl.loops.RunCheckpoint``
writes, with a check of their format and of the ``meta`` fields that identify a run."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from torchrl.checkpoint import (
    Checkpoint,
    JSONCheckpointAdapter,
    StateDictCheckpointAdapter,
    resolve_checkpoint_path,
)
from torchrl.checkpoint import CheckpointError as TorchRLCheckpointError

# 3: torchrl.checkpoint folders checkpoint-<n>/, the format and meta in the manifest's metadata
# (2: one torch.save file, checkpoint.pt)
CHECKPOINT_FORMAT = 3
CHECKPOINT_PREFIX = "checkpoint"  # <run>/checkpoint-<n>: n counts the run folder's saves

# Components a reader gets without the live object (state dicts, JSON values); the others
# (a replay buffer's dumps) come as the folder holding their files.
_READABLE = {StateDictCheckpointAdapter.adapter_id, JSONCheckpointAdapter.adapter_id}


class CheckpointError(TorchRLCheckpointError):
    """A checkpoint is missing, unreadable or belongs to another configuration."""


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
    try:
        return resolve_checkpoint_path(path, prefix=CHECKPOINT_PREFIX)
    except FileNotFoundError:
        pass
    old = " (its checkpoint.pt is an earlier version's single-file checkpoint, which this version does not read)"
    raise CheckpointError(
        f"resume: no checkpoint at '{path}' (a folder {CHECKPOINT_PREFIX}-<n>/)"
        f"{old if (path / 'checkpoint.pt').is_file() else ''}. Start without resume=true, or "
        "point output_dir at the folder of the run to continue."
    )


def check_checkpoint(path: str | Path, expected_meta: dict[str, Any]) -> Path:
    """Find the newest checkpoint and check its format and ``meta`` fields.

    ``find_checkpoint(path)``, checked against this version's format and ``expected_meta``.

    Args:
        path: the run folder, or a checkpoint folder.
        expected_meta: the ``meta`` fields (env, obs type, model size, ...) the checkpoint must
            have.

    Returns:
        The checkpoint folder.

    Raises:
        CheckpointError: if it cannot be read, if its format differs, or if a ``meta`` field
            differs from ``expected_meta``; the message names the field and both values.
    """
    path = find_checkpoint(path)
    try:
        info = Checkpoint.manifest(path)["metadata"]
    except (TorchRLCheckpointError, OSError, ValueError, KeyError) as err:
        raise CheckpointError(f"resume: checkpoint '{path}' cannot be read ({err}).") from err
    if info.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(
            f"resume: checkpoint '{path}' has format {info.get('format')!r}; this version reads "
            f"format {CHECKPOINT_FORMAT}."
        )
    for field, expected in expected_meta.items():
        found = info["meta"].get(field)
        if found != expected:
            raise CheckpointError(
                f"resume: checkpoint '{path}' was written with {field}={found!r} but this run "
                f"has {field}={expected!r}; use the same {field} or another output_dir."
            )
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
