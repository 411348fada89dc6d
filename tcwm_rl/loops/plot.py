"""Figures: the online learning curve and the goal-reaching evaluation summary.

Drawn on a bare ``matplotlib.figure.Figure`` and saved with ``fig.savefig``: no pyplot, so
the user's matplotlib backend is never switched, and matplotlib is imported only when a
figure is drawn.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from tcwm_rl.loops.goal_eval import GoalEvalResult


def plot_learning_curve(
    steps: Sequence[int],
    returns: Sequence[float],
    path: str | Path,
    title: str,
    random_return: float | None = None,
    stds: Sequence[float] | None = None,
    train_returns: Sequence[tuple[int, float]] = (),
    action_repeat: int = 1,
) -> Path:
    """Plot the online learning curve and save it to ``path``.

    Evaluation return against agent steps (with a +-1 std band when ``stds`` is given), the
    returns of the training episodes as light dots, and the random policy's return as a line;
    the top axis counts env (physics) steps, agent steps x ``action_repeat``.

    Args:
        steps: the agent steps of the evaluations.
        returns: the evaluation returns, one per step.
        path: the file the figure is saved to.
        title: the figure's title.
        random_return: the random policy's return; None: no line.
        stds: the evaluation returns' standard deviations; None: no band.
        train_returns: the training episodes' ``(agent steps, return)`` pairs.
        action_repeat: env (physics) steps per agent step.

    Returns:
        ``path`` as a ``Path``.
    """
    from matplotlib.figure import Figure

    fig = Figure(figsize=(5, 3.4), dpi=120)
    ax = fig.subplots()
    if train_returns:
        x, y = zip(*train_returns, strict=True)
        ax.scatter(x, y, s=10, color="tab:blue", alpha=0.3, linewidths=0, label="training episodes")
    ax.plot(steps, returns, marker="o", color="tab:blue", label="evaluation")
    if stds is not None:
        low = [r - s for r, s in zip(returns, stds, strict=True)]
        high = [r + s for r, s in zip(returns, stds, strict=True)]
        ax.fill_between(steps, low, high, color="tab:blue", alpha=0.15, linewidth=0)
    if random_return is not None:
        ax.axhline(random_return, color="gray", linestyle="--", label="random policy")
    ax.set_xlabel("agent steps")
    physics = ax.secondary_xaxis(
        "top", functions=(lambda x: x * action_repeat, lambda x: x / action_repeat)
    )
    physics.set_xlabel(f"physics steps (agent steps x {action_repeat})")
    ax.set_ylabel("return")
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
    """Plot the goal-reaching evaluation summary and save it to ``path``.

    Training losses against updates, next to success rates (with 95% intervals) of the
    planner and of the random policy on the same goal-reaching tasks.

    Args:
        history: the training metrics, one dict per logged update (with ``update``).
        planned: the planner's evaluation result.
        baseline: the random policy's evaluation result on the same tasks.
        path: the file the figure is saved to.
        title: the figure's title.

    Returns:
        ``path`` as a ``Path``.
    """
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
