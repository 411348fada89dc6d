"""What a resumed run takes from its config rather than its checkpoint: the optimiser's
hyperparameters that the config changed, and the end of the run (``steps=``)."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

import torch

# Entries of a param group that are not settings: its parameters and their names.
_NOT_SETTINGS = ("params", "param_names")


def group_settings(group: dict[str, Any]) -> dict[str, Any]:
    """The hyperparameters of an optimiser's param group, as its config sets them.

    A group that a torch lr scheduler drives holds its config's lr as ``initial_lr`` (the
    scheduler's base) and a scheduled ``lr``; its ``lr`` is then left out.

    Args:
        group: a param group of an optimiser.

    Returns:
        The group's settings by name (``lr`` or ``initial_lr``, ``betas``, ``eps``,
        ``weight_decay``, ...).
    """
    skip = {*_NOT_SETTINGS, *(("lr",) if "initial_lr" in group else ())}
    return {key: value for key, value in group.items() if key not in skip}


def _same(a: Any, b: Any) -> bool:
    """Whether two settings are equal (tensors by value, tuples and lists alike)."""
    if torch.is_tensor(a) or torch.is_tensor(b):
        return torch.equal(torch.as_tensor(a), torch.as_tensor(b))
    if isinstance(a, tuple | list) and isinstance(b, tuple | list):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b, strict=True))
    return a == b


def keep_config_settings(
    optimizer: torch.optim.Optimizer, built: list[dict[str, Any]], name: str
) -> list[str]:
    """Put back the settings that the config changed since the checkpoint was written.

    ``built`` are the settings of the optimiser as this run's config built it
    (:func:`group_settings` before the checkpoint's state was loaded). The same config builds
    the same settings, so a setting that differs from the checkpoint's was changed by the
    user (``optim.lr=...`` on the command line) and wins; an unchanged one leaves the
    checkpoint's. A scheduled group's ``lr`` is left to whoever schedules it (the offline
    loop sets its scheduler's ``base_lrs`` and ``lr`` from ``initial_lr``, the ``Updater``'s
    own schedule reads ``initial_lr`` at every step). A setting the checkpoint lacks takes
    the config's.

    Args:
        optimizer: the optimiser, holding the checkpoint's state.
        built: the settings of each of its param groups as the config built them.
        name: the optimiser's name, for the notes.

    Returns:
        One note per setting the config changed: the optimiser, group, key and both values.
    """
    notes = []
    for index, (group, settings) in enumerate(zip(optimizer.param_groups, built, strict=True)):
        for key, value in settings.items():
            if key not in group:
                group[key] = value
                continue
            saved = group[key]
            if _same(saved, value):
                continue
            group[key] = value
            shown = "lr" if key == "initial_lr" else key
            notes.append(
                f"resume: optimiser '{name}' group {index}: {shown}={value!r} from the config "
                f"replaces the checkpoint's {saved!r}"
            )
    return notes


def say_finished(run_dir: str | Path, done: int, unit: str, key: str, total: int) -> None:
    """Say on stderr that a resumed run has nothing left to train.

    Args:
        run_dir: the run folder.
        done: the checkpoint's count.
        unit: the count's unit (``agent steps``, ``updates``).
        key: the config key of the run's length (``steps``, ``train.steps``).
        total: the run's length in ``unit``.
    """
    sys.stderr.write(
        f"resume: the run in '{run_dir}' is already at {done} {unit} of {total} ({key}); "
        f"nothing to train: raise {key}= to continue it.\n"
    )
