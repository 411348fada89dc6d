"""Checkpoint files: ``{"format", "meta", "state"}`` written atomically with ``torch.save``
and read back with a check of their format and of the ``meta`` fields that identify a run."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch

from tcwm_rl.utils.files import atomic_write

# 2: both loops keep their learner under "updater" (loss, optimisers by name, update count)
CHECKPOINT_FORMAT = 2


class CheckpointError(RuntimeError):
    """A checkpoint is missing, unreadable or belongs to another configuration."""


def save_checkpoint(path: str | Path, state: dict[str, Any], meta: dict[str, Any]) -> Path:
    """Write ``{"format", "meta", "state"}`` to ``path`` through ``atomic_write`` (a killed
    run leaves either the previous checkpoint or the new one, never half of one)."""
    path = Path(path)
    with atomic_write(path, "wb") as f:
        torch.save({"format": CHECKPOINT_FORMAT, "meta": meta, "state": state}, f)
    return path


def load_checkpoint(path: str | Path, expected_meta: dict[str, Any]) -> dict[str, Any]:
    """Read a checkpoint written by ``save_checkpoint`` and return its ``state``.

    Raises ``CheckpointError`` when the file is missing or unreadable, when its format
    differs, or when a ``meta`` field (env, obs type, model size, ...) differs from
    ``expected_meta``; the message names the field and both values.
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(
            f"resume: no checkpoint at '{path}'. Start without resume=true, or point "
            "output_dir at the folder of the run to continue."
        )
    try:
        payload = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as err:
        raise CheckpointError(f"resume: checkpoint '{path}' cannot be read ({err}).") from err
    if not isinstance(payload, dict) or payload.get("format") != CHECKPOINT_FORMAT:
        found = payload.get("format") if isinstance(payload, dict) else type(payload).__name__
        raise CheckpointError(
            f"resume: checkpoint '{path}' has format {found!r}; this version reads format "
            f"{CHECKPOINT_FORMAT}."
        )
    for field, expected in expected_meta.items():
        found = payload["meta"].get(field)
        if found != expected:
            raise CheckpointError(
                f"resume: checkpoint '{path}' was written with {field}={found!r} but this run "
                f"has {field}={expected!r}; use the same {field} or another output_dir."
            )
    return payload["state"]
