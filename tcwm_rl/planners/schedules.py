"""Search settings that change over training: TD-MPC's ``std_schedule`` and ``horizon_schedule``
(nicklashansen/tdmpc ``cfgs/default.yaml``, ``helper.py: linear_schedule``)."""

from __future__ import annotations

from dataclasses import dataclass

from tcwm_rl.planners.mpc import LatentMPC


@dataclass(frozen=True)
class LinearSchedule:
    """``start`` at step 0 to ``end`` at ``steps``, linearly, then ``end`` (the reference's
    ``linear(start, end, steps)``).

    Raises:
        ValueError: if ``steps`` < 1.
    """

    start: float
    end: float
    steps: int

    def __post_init__(self) -> None:
        if self.steps < 1:
            raise ValueError(f"LinearSchedule: steps must be >= 1, got {self.steps}.")

    def __call__(self, step: int) -> float:
        mix = min(max(step / self.steps, 0.0), 1.0)
        return (1.0 - mix) * self.start + mix * self.end


class PlannerSchedule:
    """Sets a planner's ``min_std`` and ``horizon`` from the agent step count.

    ``schedule(planner, agent_steps)``: ``min_std`` (the lower clamp of the refitted std) from
    ``min_std``, ``horizon`` as ``int(min(max_horizon, horizon(step)))``, as TD-MPC's
    ``plan`` and ``update`` read them. The online loop calls it after each batch's updates.

    Args:
        min_std: the schedule of ``min_std``; None: fixed.
        horizon: the schedule of the horizon; None: fixed.
        max_horizon: the horizon's upper bound (the reference's ``horizon``).

    Raises:
        ValueError: if ``horizon`` is given without ``max_horizon``.
    """

    def __init__(
        self,
        min_std: LinearSchedule | None = None,
        horizon: LinearSchedule | None = None,
        max_horizon: int | None = None,
    ) -> None:
        if horizon is not None and max_horizon is None:
            raise ValueError("PlannerSchedule: a horizon schedule needs max_horizon.")
        self.min_std, self.horizon, self.max_horizon = min_std, horizon, max_horizon

    def settings(self, step: int) -> dict[str, float | int]:
        """The search settings at agent step ``step``."""
        out: dict[str, float | int] = {}
        if self.min_std is not None:
            out["min_std"] = self.min_std(step)
        if self.horizon is not None:
            out["horizon"] = max(1, int(min(self.max_horizon, self.horizon(step))))
        return out

    def __call__(self, planner: LatentMPC, step: int) -> None:
        settings = self.settings(step)
        if settings:
            planner.set_search(**settings)
