"""Learning-rate schedules of the offline loop, as multipliers of each group's base lr for a
scheduler position (an update, or an epoch with ``train.schedule_interval=epoch``), driven by
``torch.optim.lr_scheduler.LambdaLR``."""

from __future__ import annotations

import math

import torch
from torch.optim.lr_scheduler import LambdaLR

LR_SCHEDULES = ("constant", "cosine", "warmup_cosine")


def warmup_length(total: int, warmup_steps: int, warmup_fraction: float) -> int:
    """The number of warm-up positions of a schedule.

    ``warmup_steps`` when > 0, else ``max(1, int(warmup_fraction * total))`` when
    ``warmup_fraction`` > 0 (LeWM's ``max(1, int(0.01 * total_steps))``), else 0.

    Args:
        total: the number of scheduler positions.
        warmup_steps: the warm-up positions; > 0 takes precedence over ``warmup_fraction``.
        warmup_fraction: the warm-up as a fraction of ``total``, used when ``warmup_steps`` is 0.

    Returns:
        The number of warm-up positions.
    """
    if warmup_steps > 0:
        return warmup_steps
    return max(1, int(warmup_fraction * total)) if warmup_fraction > 0 else 0


def lr_factor(schedule: str, position: int, total: int, warmup: int) -> float:
    """The multiplier of the base lr at scheduler ``position`` (0-based) of ``total``.

    - ``constant``: 1 after a warm-up of ``min(1, (position + 1) / warmup)``.
    - ``cosine``: that warm-up times ``(1 + cos(pi * min(position / total, 1))) / 2``.
    - ``warmup_cosine``: stable-pretraining's ``LinearWarmupCosineAnnealingLR`` with
      ``warmup_start_lr=0`` and ``eta_min=0`` (LeWM's schedule): ``position / warmup`` while
      ``position < warmup`` (0 at the first update), then
      ``(1 + cos(pi * (position - warmup) / (total - warmup))) / 2``, and 0 (``eta_min``)
      from ``total`` on (the position a scheduler reaches after the last update).

    Args:
        schedule: one of ``LR_SCHEDULES``.
        position: the scheduler position (0-based).
        total: the number of scheduler positions.
        warmup: the number of warm-up positions.

    Returns:
        The multiplier of the base lr.

    Raises:
        ValueError: if ``schedule`` is not one of ``LR_SCHEDULES``.
    """
    if schedule == "warmup_cosine":
        if position >= total:
            return 0.0
        if position < warmup:
            return position / warmup
        return (1 + math.cos(math.pi * (position - warmup) / (total - warmup))) / 2
    ramp = min(1.0, (position + 1) / warmup) if warmup else 1.0
    if schedule == "cosine":
        return ramp * 0.5 * (1.0 + math.cos(math.pi * min(position / total, 1.0)))
    if schedule == "constant":
        return ramp
    raise ValueError(f"train.lr_schedule must be one of {LR_SCHEDULES}, got {schedule!r}.")


def make_lr_scheduler(
    optimizer: torch.optim.Optimizer, schedule: str, total: int, warmup: int
) -> LambdaLR:
    """A ``LambdaLR`` over every group of ``optimizer`` with ``lr_factor``.

    Stepping it once per position sets each group's lr to its base lr x the factor of the
    next position. ``LambdaLR`` rather than ``SequentialLR(LinearLR, CosineAnnealingLR)``:
    ``LinearLR`` cannot start at factor 0 (LeWM's first update) and ``CosineAnnealingLR``
    updates recursively, so it drifts from the closed form by rounding.

    Args:
        optimizer: the optimizer whose groups' lrs it sets.
        schedule: one of ``LR_SCHEDULES`` (see :func:`lr_factor`).
        total: the number of scheduler positions.
        warmup: the number of warm-up positions.

    Returns:
        The scheduler.
    """
    return LambdaLR(optimizer, lambda position: lr_factor(schedule, position, total, warmup))
