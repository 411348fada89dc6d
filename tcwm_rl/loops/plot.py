"""Figures: the online learning curve and the goal-reaching evaluation summary.

Drawn on a bare ``matplotlib.figure.Figure`` and saved with ``fig.savefig``: no pyplot, so
the user's matplotlib backend is never switched, and matplotlib is imported only when a
figure is drawn.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from tcwm_rl.loops.goal_eval import GoalEvalResult


def plot_learning_curve(
    steps: list[int],
    returns: list[float],
    path: str | Path,
    title: str,
    random_return: float | None = None,
) -> Path:
    """Evaluation return against env steps, with the random policy's return as a line."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(5, 3.2), dpi=120)
    ax = fig.subplots()
    ax.plot(steps, returns, marker="o", label="agent")
    if random_return is not None:
        ax.axhline(random_return, color="gray", linestyle="--", label="random policy")
    ax.set_xlabel("env steps")
    ax.set_ylabel("evaluation return")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path)
    return path


def plot_goal_eval(
    history: list[dict[str, float]],
    planned: GoalEvalResult,
    baseline: GoalEvalResult,
    path: str | Path,
    title: str,
) -> Path:
    """Training losses against updates, next to success rates (with 95% intervals) of the
    planner and of the random policy on the same goal-reaching tasks."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(8, 3.2), dpi=120)
    left, right = fig.subplots(1, 2)
    updates = [h["update"] for h in history]
    keys = [k for k in (history[0] if history else {}) if k.endswith("_mse") or k == "sigreg"]
    for key in keys:
        left.plot(updates, [h[key] for h in history], label=key)
    left.set_yscale("log")
    left.set_xlabel("updates")
    left.set_title("training")
    left.grid(alpha=0.3)
    if keys:
        left.legend()
    rates = [planned.success_rate, baseline.success_rate]
    intervals = [planned.confidence_interval, baseline.confidence_interval]
    errors = [
        [r - lo for r, (lo, _) in zip(rates, intervals, strict=True)],
        [hi - r for r, (_, hi) in zip(rates, intervals, strict=True)],
    ]
    right.bar(["planner", "random"], rates, yerr=errors, color=["tab:blue", "tab:gray"], capsize=4)
    right.set_ylim(0, 1)
    right.set_ylabel("success rate")
    right.set_title(f"{len(planned.successes)} episodes")
    fig.suptitle(title)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path)
    return path
