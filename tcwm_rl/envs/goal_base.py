"""``PixelGoalEnv``: what the goal-image envs (TwoRoom, PushT, Reacher, Cube) share."""

from __future__ import annotations

from typing import Any

import gymnasium
import numpy as np
from gymnasium import spaces


def check_positive(name: str, value: float, default: float) -> None:
    """Checks that ``value > 0``.

    Args:
        name: the argument's name, for the message.
        value: the value to check.
        default: the argument's default, for the message.

    Raises:
        ValueError: naming ``name`` and its default unless ``value > 0``.
    """
    if not value > 0:
        raise ValueError(f"{name} must be > 0 (e.g. the default {default}), got {value!r}")


class PixelGoalEnv(gymnasium.Env):
    """Base of the goal envs.

    Holds the common constructor checks, the observation space
    (``"pixels"`` / ``"goal_pixels"`` uint8 ``[H, W, 3]``, ``"proprio"`` / ``"goal_proprio"``
    float32 from one ``proprio`` box), an action box in ``[-1, 1]``, the reset guard,
    ``goal_state`` and ``render()``.

    A subclass calls ``_init_goal_env`` in its constructor, sets ``_started`` and ``_goal``
    in ``reset``, and implements ``get_state`` and ``render_state``.
    """

    def _init_goal_env(
        self,
        image_size: int,
        max_episode_steps: int,
        render_mode: str | None,
        proprio: spaces.Box,
        action_dim: int,
        default_episode_steps: int = 100,
    ) -> None:
        """Check and set ``image_size``, ``max_episode_steps`` and ``render_mode``; build the
        spaces. Raises ValueError naming the bad argument and a valid value."""
        if int(image_size) != image_size or image_size < 8:
            raise ValueError(f"image_size must be an integer >= 8 (e.g. 64), got {image_size!r}")
        if int(max_episode_steps) != max_episode_steps or max_episode_steps < 1:
            raise ValueError(
                f"max_episode_steps must be a positive integer (e.g. {default_episode_steps}), "
                f"got {max_episode_steps!r}"
            )
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be 'rgb_array' or None, got {render_mode!r}")
        self.image_size = int(image_size)
        self.max_episode_steps = int(max_episode_steps)
        self.render_mode = render_mode
        size = self.image_size
        image = spaces.Box(0, 255, (size, size, 3), np.uint8)
        self.observation_space = spaces.Dict(
            {"pixels": image, "proprio": proprio, "goal_pixels": image, "goal_proprio": proprio}
        )
        self.action_space = spaces.Box(-1.0, 1.0, (action_dim,), np.float32)
        self._goal_pixels = np.zeros((size, size, 3), np.uint8)
        self._started = False
        self._steps = 0

    def _require_reset(self) -> None:
        if not self._started:
            raise RuntimeError(
                f"{type(self).__name__}: call reset() before step()/render()/get_state()"
            )

    @property
    def goal_state(self) -> np.ndarray:
        """Copy of the goal state (same layout as :meth:`get_state`)."""
        self._require_reset()
        return self._goal.copy()

    def render(self) -> np.ndarray | None:
        """The current frame (``render_mode="rgb_array"``), else None."""
        if self.render_mode != "rgb_array":
            return None
        return self.render_state(self.get_state())

    @staticmethod
    def _checked_state(name: str, value: Any, dim: int, layout: str) -> np.ndarray:
        """``options[name]`` as a float64 ``[dim]`` array; ValueError naming ``name`` and
        ``layout`` (what a state holds) when it has another shape or is not finite."""
        state = np.asarray(value, np.float64)
        if state.shape != (dim,) or not np.all(np.isfinite(state)):
            raise ValueError(f"options[{name!r}] must be a finite {layout}, got {value!r}")
        return state
