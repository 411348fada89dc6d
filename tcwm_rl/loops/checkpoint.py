"""Atomic checkpoints and the RNG state that makes a resumed run continue exactly."""

from __future__ import annotations

import os
import random
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import torch

CHECKPOINT_FORMAT = 1


class CheckpointError(RuntimeError):
    """A checkpoint is missing, unreadable or belongs to another configuration."""


def capture_rng() -> dict[str, Any]:
    """The state of Python's, NumPy's and torch's generators (CUDA too when present)."""
    state = {
        "python": random.getstate(),
        "numpy": np.random.get_state(),
        "torch": torch.get_rng_state(),
    }
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def restore_rng(state: dict[str, Any]) -> None:
    random.setstate(state["python"])
    np.random.set_state(state["numpy"])
    torch.set_rng_state(state["torch"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def save_checkpoint(path: str | Path, state: dict[str, Any], meta: dict[str, Any]) -> Path:
    """Write ``{"format", "meta", "state"}`` to ``path`` atomically: a temporary file in the
    same folder, flushed to disk, then renamed over ``path`` (a killed run leaves either
    the previous checkpoint or the new one, never half of one)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            torch.save({"format": CHECKPOINT_FORMAT, "meta": meta, "state": state}, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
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


def load_optimizer_state(optimizer: torch.optim.Optimizer, state: dict[str, Any]) -> None:
    """``optimizer.load_state_dict(state)``, then each per-parameter state tensor laid out
    in memory as its parameter (e.g. channels_last conv weights): torch 2.13's fused Adam
    steps over raw storage, so a state saved in another layout (a checkpoint written before
    a module switched to channels_last) would scramble every update."""
    optimizer.load_state_dict(state)
    for group in optimizer.param_groups:
        for param in group["params"]:
            per_param = optimizer.state.get(param, {})
            for key, value in per_param.items():
                if (
                    torch.is_tensor(value)
                    and value.shape == param.shape
                    and value.stride() != param.stride()
                ):
                    per_param[key] = torch.empty_like(param, dtype=value.dtype).copy_(value)
