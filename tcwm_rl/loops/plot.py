"""Learning-curve figure from the evaluation history."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt


def plot_learning_curve(
    steps: list[int],
    returns: list[float],
    path: str | Path,
    title: str,
    random_return: float | None = None,
) -> Path:
    """Evaluation return against env steps, with the random policy's return as a line."""
    fig, ax = plt.subplots(figsize=(5, 3.2), dpi=120)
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
    plt.close(fig)
    return path
