"""Reacher as a goal env: bring dm_control's two-link arm to a joint configuration
given as an image.

Physics is dm_control's ``suite.load("reacher", "easy")`` (0.02 s per physics step, torque
control, contacts disabled); its task (a random target sphere, sparse reward) is not
used. The goal is a joint configuration; the target sphere is made invisible in the
model, so a goal image is just the arm at the goal. Frames come from the top-down
camera 0 (``"fixed"``) of a second ``Physics`` sharing the model, set to the state to
draw, so the live simulation is never touched by rendering.

State ``[q_shoulder, q_wrist, dq_shoulder, dq_wrist]`` (rad, rad/s): dm_control's
full physics state (qpos, qvel; there are no actuator activations).

Success is stable-worldmodel's (LeWM's) Reacher criterion
(``envs/dmcontrol/custom_tasks/reacher.py: ReacherQPosMatchTask.get_termination``): every
joint angle strictly within ``success_tolerance`` (0.05 rad) of the goal's. Like the
reference it compares raw angles: a shoulder wound a full turn away from the goal's is not
a success, though the arm looks the same. ``success_fingertip=True`` is the lenient
criterion measured before: the fingertip (the ``"finger"`` sphere) strictly within
``success_radius`` (0.05 m) of the fingertip at the goal's angles, which also accepts the
mirrored elbow and joint errors of ~0.2 rad.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from dm_control import suite
from dm_control.mujoco import Physics
from gymnasium import spaces

from tcwm_rl.envs.goal_base import PixelGoalEnv, check_positive
from tcwm_rl.envs.rendering import keep_egl_display_at_exit, use_small_shadow_map

# stable-worldmodel's ReacherQPosMatchTask threshold: |qpos - goal qpos| < 0.05 rad per joint.
DEFAULT_SUCCESS_TOLERANCE = 0.05
# The lenient fingertip criterion's radius (m): the easy target's radius.
DEFAULT_SUCCESS_RADIUS = 0.05
# dm_control's wrist joint range; the shoulder is unlimited.
WRIST_LIMIT = math.radians(160.0)


def _make_current(physics: Physics) -> None:
    """Re-binds ``physics``' GL context (see ``tcwm_rl.envs.dmc.RebindGLContext``)."""
    if physics._contexts is None:  # not rendered yet: the first render binds it
        return
    gl = physics.contexts.gl
    with gl.make_current() as ctx:
        ctx.call(gl._platform_make_current)


def reacher_proprio(state: np.ndarray) -> np.ndarray:
    """The proprio vector of a reacher state (winding-free).

    Args:
        state: ``[q_shoulder, q_wrist, dq_shoulder, dq_wrist]``.

    Returns:
        float32 ``[cos q0, sin q0, cos q1, sin q1, dq0, dq1]``.
    """
    state = np.asarray(state, np.float64)
    q, dq = state[:2], state[2:4]
    return np.concatenate([np.stack([np.cos(q), np.sin(q)], -1).reshape(4), dq]).astype(np.float32)


class ReacherGoalEnv(PixelGoalEnv):
    """dm_control reacher; reach a goal joint configuration given as an image.

    Observation (``spaces.Dict``): ``"pixels"`` uint8 ``[H, W, 3]``, ``"proprio"``
    float32 ``[6]`` (:func:`reacher_proprio`: cos/sin of both joints, both joint
    velocities), ``"goal_pixels"`` uint8 ``[H, W, 3]`` (the arm at the goal),
    ``"goal_proprio"`` float32 ``[6]`` (the goal state's).
    Action: float32 ``[2]`` joint torques in ``[-1, 1]`` (dm_control's controls), held for
    ``action_repeat`` physics steps; like stable-worldmodel's wrapper, a step stops at the
    first physics step where the success criterion holds.
    Reward: minus the fingertip distance to the goal's fingertip. ``terminated`` is
    always False; ``truncated`` after ``max_episode_steps`` steps. ``info``:
    ``"success"`` (:meth:`is_success`) and ``"state"``.

    Args:
        image_size: rendered height = width (>= 8).
        success_tolerance: per-joint angle error counted as success (rad; the reference's).
        success_fingertip: the lenient criterion instead: fingertip within ``success_radius``.
        success_radius: fingertip distance to the goal's counted as success with
            ``success_fingertip`` (m).
        action_repeat: physics steps (0.02 s each) per env step; stable-worldmodel's Reacher
            takes 2, the datasets here were collected with 1.
        reference_frames: render as stable-worldmodel's Reacher does (MuJoCo's 4096-texel
            shadow map: equal frames); the default shrinks the shadow map
            (:func:`~tcwm_rl.envs.rendering.use_small_shadow_map`, ~2.3x faster on a CPU).
        max_episode_steps: steps before ``truncated``.
        camera_id: dm_control camera for the frames (0: top-down ``"fixed"``).
        render_mode: ``"rgb_array"`` or None.

    Raises:
        ValueError: on a bad argument; the message names it and a valid value.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 50}

    def __init__(
        self,
        image_size: int = 64,
        success_tolerance: float = DEFAULT_SUCCESS_TOLERANCE,
        success_fingertip: bool = False,
        success_radius: float = DEFAULT_SUCCESS_RADIUS,
        action_repeat: int = 1,
        reference_frames: bool = False,
        max_episode_steps: int = 100,
        camera_id: int = 0,
        render_mode: str | None = "rgb_array",
    ):
        proprio = spaces.Box(-np.inf, np.inf, (6,), np.float32)
        self._init_goal_env(image_size, max_episode_steps, render_mode, proprio, action_dim=2)
        check_positive("success_tolerance", success_tolerance, DEFAULT_SUCCESS_TOLERANCE)
        check_positive("success_radius", success_radius, DEFAULT_SUCCESS_RADIUS)
        if int(action_repeat) != action_repeat or action_repeat < 1:
            raise ValueError(
                f"action_repeat must be a positive integer (1, or 2 as stable-worldmodel), "
                f"got {action_repeat!r}"
            )
        self._physics: Physics = suite.load("reacher", "easy").physics
        if int(camera_id) != camera_id or not 0 <= camera_id < self._physics.model.ncam:
            raise ValueError(
                f"camera_id must be an integer in [0, {self._physics.model.ncam}) "
                f"(0: the top-down camera), got {camera_id!r}"
            )
        self.success_tolerance = float(success_tolerance)
        self.success_fingertip = bool(success_fingertip)
        self.success_radius = float(success_radius)
        self.action_repeat = int(action_repeat)
        self.camera_id = int(camera_id)

        self._physics.named.model.geom_rgba["target", 3] = 0.0  # hide the task's target
        if not reference_frames:
            use_small_shadow_map(self._physics.model)
        self._canvas = self._physics.copy(share_model=True)
        self._rendered = False
        self._goal = np.zeros(4)
        self._goal_fingertip = np.zeros(2)

    # ------------------------------------------------------------------ state

    def get_state(self) -> np.ndarray:
        """``[q_shoulder, q_wrist, dq_shoulder, dq_wrist]`` (float64 copy)."""
        self._require_reset()
        return self._physics.get_state()

    def _set_canvas(self, state: np.ndarray) -> None:
        self._canvas.set_state(np.asarray(state, np.float64))
        self._canvas.forward()

    def fingertip(self, state: np.ndarray) -> np.ndarray:
        """World ``[x, y]`` of the fingertip at ``state``'s joint angles.

        Args:
            state: a :meth:`get_state` vector.

        Returns:
            The fingertip's world ``[x, y]``.
        """
        self._set_canvas(state)
        return self._canvas.named.data.geom_xpos["finger", :2].copy()

    def is_success(self, state: np.ndarray, goal_state: np.ndarray) -> bool:
        """Whether ``state`` reaches ``goal_state``.

        True if both joint angles of ``state`` are strictly within ``success_tolerance`` of
        ``goal_state``'s (raw angles, as the reference); with ``success_fingertip``, if its
        fingertip is strictly within ``success_radius`` of the goal's.

        Args:
            state: a :meth:`get_state` vector.
            goal_state: the goal's :meth:`get_state` vector.

        Returns:
            True on success.
        """
        if self.success_fingertip:
            distance = np.linalg.norm(self.fingertip(state) - self.fingertip(goal_state))
            return bool(distance < self.success_radius)
        error = np.abs(np.asarray(state, np.float64)[:2] - np.asarray(goal_state, np.float64)[:2])
        return bool(np.all(error < self.success_tolerance))

    def render_state(self, state: np.ndarray) -> np.ndarray:
        """The arm at ``state`` (target hidden).

        Args:
            state: a :meth:`get_state` vector.

        Returns:
            uint8 ``[H, W, 3]``.
        """
        self._set_canvas(state)
        _make_current(self._canvas)
        size = self.image_size
        image = self._canvas.render(size, size, camera_id=self.camera_id)
        if not self._rendered:  # the first render created the EGL exit hook
            keep_egl_display_at_exit()
            self._rendered = True
        return image

    def _check_state(self, name: str, value: Any) -> np.ndarray:
        layout = "[q_shoulder, q_wrist, dq_shoulder, dq_wrist] array (rad, rad/s)"
        return self._checked_state(name, value, 4, layout)

    def _sample_state(self) -> np.ndarray:
        """Joint angles as dm_control draws them (shoulder uniform, wrist in its range), at rest."""
        rng = self.np_random
        return np.array(
            [rng.uniform(-math.pi, math.pi), rng.uniform(-WRIST_LIMIT, WRIST_LIMIT), 0, 0]
        )

    # ------------------------------------------------------------------ gym API

    def _observation(self, state: np.ndarray) -> dict[str, np.ndarray]:
        return {
            "pixels": self.render_state(state),
            "proprio": reacher_proprio(state),
            "goal_pixels": self._goal_pixels.copy(),
            "goal_proprio": reacher_proprio(self._goal),
        }

    def _goal_distance(self, state: np.ndarray) -> float:
        return float(np.linalg.norm(self.fingertip(state) - self._goal_fingertip))

    def _info(self, state: np.ndarray) -> dict[str, Any]:
        return {"success": self.is_success(state, self._goal), "state": state}

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        """Sets (or draws, at rest) the start state and the goal state.

        ``options`` may hold ``"state"`` and/or ``"goal_state"`` (4-vectors, float32
        accepted); a missing one is drawn independently. Only the goal's joint angles
        matter for the goal image and success; its velocities go into ``goal_proprio``.

        Args:
            seed: seeds this env's RNG (gymnasium's ``reset(seed=...)``).
            options: may hold ``"state"`` and/or ``"goal_state"`` (see above).

        Returns:
            The observation and the info dict.

        Raises:
            ValueError: for a state of the wrong shape or not finite.
        """
        super().reset(seed=seed)
        options = options or {}
        state, goal = options.get("state"), options.get("goal_state")
        state = self._sample_state() if state is None else self._check_state("state", state)
        goal = self._sample_state() if goal is None else self._check_state("goal_state", goal)
        with self._physics.reset_context():
            self._physics.set_state(state)
        self._started = True
        self._goal = goal
        self._goal_fingertip = self.fingertip(goal)
        self._goal_pixels = self.render_state(goal)
        self._steps = 0
        state = self.get_state()
        return self._observation(state), self._info(state)

    def step(
        self, action: np.ndarray
    ) -> tuple[dict[str, np.ndarray], float, bool, bool, dict[str, Any]]:
        """Applies ``clip(action, -1, 1)`` as joint torques for ``action_repeat`` physics steps.

        Each physics step takes 0.02 s; the loop stops after the first one that reaches the
        goal.

        Args:
            action: the action (see the class doc).

        Returns:
            The observation, the reward, ``terminated``, ``truncated`` and the info dict.
        """
        self._require_reset()
        self._physics.set_control(np.clip(np.asarray(action, np.float64).reshape(2), -1.0, 1.0))
        for _ in range(self.action_repeat):
            self._physics.step()
            if self.is_success(self._physics.get_state(), self._goal):
                break
        self._steps += 1
        state = self.get_state()
        truncated = self._steps >= self.max_episode_steps
        reward = -self._goal_distance(state)
        return self._observation(state), reward, False, truncated, self._info(state)

    def close(self) -> None:
        for physics in (self._canvas, self._physics):
            physics.free()
