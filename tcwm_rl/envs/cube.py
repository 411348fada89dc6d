"""Cube as a goal env: move OGBench's single cube to a goal scene given as an image.

Physics is OGBench's ``visual-cube-single-v0`` (``ogbench.manipspace.envs.cube_env.CubeEnv``
with its registered arguments, in ``mode="data_collection"``): a UR5e arm with a Robotiq
2F-85 gripper and one 4 cm cube, 0.05 s per step (25 physics steps of 2 ms), relative
end-effector control through OGBench's IK. OGBench's target cube (a mocap body) is
already invisible in the visual envs (alpha 0, ``visualize_info=False``), so no marker
shows in any frame; the goal is only given as an image. Frames come from OGBench's pixel
camera ``"front_pixels"`` (translucent arm, purple gripper, as in its datasets), rendered by
a ``mujoco.Renderer`` from a second ``MjData`` set to the state to draw, so rendering never
touches the live simulation. ``reference_frames=True`` renders as stable-worldmodel's (LeWM's)
``swm/OGBCube-v0`` does: an opaque arm (OGBench's ``pixel_transparent_arm=False``; the
reference builds its env with state observations, where OGBench's pixel-mode translucency
never applies) and MuJoCo's full shadow map: equal frames for the same state.

State ``[qpos (21), qvel (20)]``, float64 ``[41]``: MuJoCo's full physics state (there
are no actuator activations; the controls are recomputed from the state at every step).
``qpos`` is the 6 arm joint angles, the 8 gripper joints and the cube's free joint
(``xyz`` in m, then the ``wxyz`` quaternion); ``qvel`` has the 14 joint velocities and the
cube's 6. The solver warm start is not part of it, so a trajectory replayed from a stored
state matches the original to solver tolerance, not bit for bit.

Success is OGBench's rule for cube tasks (``CubeEnv._compute_successes``), which
stable-worldmodel's cube env keeps: the cube's position within 0.04 m (inclusive, ``<=``) of
the target cube's position, here the goal state's cube position (the reference's evaluation
sets its target there). Orientation and the arm are ignored.
"""

from __future__ import annotations

from typing import Any

import gymnasium
import mujoco
import numpy as np
import ogbench  # noqa: F401  (registers the OGBench envs)
from gymnasium import spaces
from ogbench.manipspace import lie
from ogbench.manipspace.envs.cube_env import CubeEnv

from tcwm_rl.envs.goal_base import PixelGoalEnv, check_positive
from tcwm_rl.envs.rendering import (
    close_at_exit,
    keep_egl_display_at_exit,
    use_small_shadow_map,
)

OGBENCH_ENV_ID = "visual-cube-single-v0"
CAMERA = "front_pixels"
# CubeEnv._compute_successes: ||cube xyz - target xyz|| <= 0.04 m.
DEFAULT_SUCCESS_THRESHOLD = 0.04
# OGBench's normalisation of the effector position in its state observations.
XYZ_CENTER = np.array([0.425, 0.0, 0.0])
XYZ_SCALE = 10.0
# Names in OGBench's model.
_CUBE_JOINT = "object_joint_0"
_PINCH_SITE = "ur5e/robotiq/pinch"
_GRIPPER_JOINT = "ur5e/robotiq/right_driver_joint"
_GRIPPER_CLOSED = 0.8  # driver joint angle of a closed gripper (OGBench's opening scale)


class _CubeSim(CubeEnv):
    """OGBench's cube env without its own pixel observation (``CubeGoalEnv`` draws frames)."""

    def compute_observation(self) -> None:
        return None


class CubeGoalEnv(PixelGoalEnv):
    """OGBench's single cube; reach a goal scene given as an image.

    Observation (``spaces.Dict``): ``"pixels"`` uint8 ``[H, W, 3]``, ``"proprio"`` float32
    ``[6]`` (:meth:`proprio`: effector position, cos/sin of its yaw, gripper opening),
    ``"goal_pixels"`` uint8 ``[H, W, 3]`` (the scene at the goal state), ``"goal_proprio"``
    float32 ``[6]`` (the goal state's).
    Action: float32 ``[5]`` in ``[-1, 1]``, OGBench's native relative end-effector
    action: ``x, y, z`` moves of up to 0.05 m, a yaw turn of up to 0.3 rad and a gripper
    opening change of up to 1 (+1 closes); targets are clipped to OGBench's workspace.
    Reward: minus the cube's distance to the goal cube position (m). ``terminated`` is
    always False (OGBench ends an episode at success); ``truncated`` after
    ``max_episode_steps`` steps. ``info``: ``"success"`` (:meth:`is_success`) and ``"state"``.

    Starts and goals are drawn as OGBench draws its data-collection scenes: the effector
    uniform in ``[0.25, 0.6] x [-0.35, 0.35] x [0.2, 0.35]`` m pointing down with a uniform
    yaw, the cube uniform in ``[0.3, 0.55] x [-0.3, 0.3]`` m on the table with a uniform yaw,
    at rest.

    Args:
        image_size: rendered height = width (>= 8).
        success_threshold: cube distance to the goal's counted as success (m, inclusive).
        max_episode_steps: steps before ``truncated`` (OGBench's limit is 200).
        reference_frames: render as stable-worldmodel's cube env does (opaque arm, full shadow
            map; see the module doc); the default is OGBench's visual env (translucent arm)
            with a small shadow map (:func:`~tcwm_rl.envs.rendering.use_small_shadow_map`).
        render_mode: ``"rgb_array"`` or None.

    Raises:
        ValueError: on a bad argument; the message names it and a valid value.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 20}

    def __init__(
        self,
        image_size: int = 64,
        success_threshold: float = DEFAULT_SUCCESS_THRESHOLD,
        max_episode_steps: int = 200,
        reference_frames: bool = False,
        render_mode: str | None = "rgb_array",
    ):
        proprio = spaces.Box(-np.inf, np.inf, (6,), np.float32)
        self._init_goal_env(
            image_size, max_episode_steps, render_mode, proprio, 5, default_episode_steps=200
        )
        check_positive("success_threshold", success_threshold, DEFAULT_SUCCESS_THRESHOLD)
        self.success_threshold = float(success_threshold)

        size = self.image_size
        kwargs = {
            **gymnasium.spec(OGBENCH_ENV_ID).kwargs,
            "width": size,
            "height": size,
            "mode": "data_collection",
            "pixel_transparent_arm": not reference_frames,
        }
        self._sim = _CubeSim(**kwargs)
        self._sim.reset(seed=0)  # compiles the model
        model = self._sim.model
        self._nq = model.nq
        cube_start = int(model.joint(_CUBE_JOINT).qposadr[0])
        self._cube = slice(cube_start, cube_start + 3)
        self._pinch = model.site(_PINCH_SITE).id
        self._gripper = model.joint(_GRIPPER_JOINT).qposadr[0]
        self.state_dim = model.nq + model.nv
        self.max_move = float(self._sim.action_high[0])  # m per step at full action

        self._canvas = mujoco.MjData(model)
        if not reference_frames:
            use_small_shadow_map(model)
        self._renderer = mujoco.Renderer(model, size, size)
        close_at_exit(self)  # frees the GL context before EGL is torn down
        keep_egl_display_at_exit()
        self._goal = np.zeros(self.state_dim)
        self._goal_proprio = np.zeros(6, np.float32)

    # ------------------------------------------------------------------ state

    def get_state(self) -> np.ndarray:
        """``[qpos, qvel]`` of the live simulation (float64 copy; see the module doc)."""
        self._require_reset()
        data = self._sim.data
        return np.concatenate([data.qpos, data.qvel])

    def _set_canvas(self, state: np.ndarray) -> mujoco.MjData:
        """The rendering ``MjData`` set to ``state``, with its kinematics computed."""
        state = np.asarray(state, np.float64)
        self._canvas.qpos[:] = state[: self._nq]
        self._canvas.qvel[:] = state[self._nq :]
        mujoco.mj_forward(self._sim.model, self._canvas)
        return self._canvas

    def cube_position(self, state: np.ndarray) -> np.ndarray:
        """World ``[x, y, z]`` of the cube's centre in ``state`` (m).

        Args:
            state: a :meth:`get_state` vector.

        Returns:
            The cube centre's world ``[x, y, z]`` (m).
        """
        return np.asarray(state, np.float64)[self._cube].copy()

    def effector_pose(self, state: np.ndarray) -> tuple[np.ndarray, float, float]:
        """The effector's pose at ``state``.

        Args:
            state: a :meth:`get_state` vector.

        Returns:
            (pinch-site ``[x, y, z]`` in m, its yaw in rad, gripper opening in [0, 1]).
        """
        canvas = self._set_canvas(state)
        rotation = lie.SO3.from_matrix(canvas.site_xmat[self._pinch].reshape(3, 3))
        opening = float(np.clip(canvas.qpos[self._gripper] / _GRIPPER_CLOSED, 0.0, 1.0))
        return canvas.site_xpos[self._pinch].copy(), float(rotation.compute_yaw_radians()), opening

    def proprio(self, state: np.ndarray) -> np.ndarray:
        """The proprio vector of ``state``.

        Args:
            state: a :meth:`get_state` vector.

        Returns:
            float32 ``[6]``: effector position as OGBench normalises it
            (``(xyz - [0.425, 0, 0]) * 10``), cos and sin of the effector yaw, gripper opening
            in [0, 1] (1: closed).
        """
        position, yaw, opening = self.effector_pose(state)
        scaled = (position - XYZ_CENTER) * XYZ_SCALE
        return np.array([*scaled, np.cos(yaw), np.sin(yaw), opening], np.float32)

    def is_success(self, state: np.ndarray, goal_state: np.ndarray) -> bool:
        """True if ``state``'s cube is within ``success_threshold`` (inclusive) of the goal's.

        Args:
            state: a :meth:`get_state` vector.
            goal_state: the goal's :meth:`get_state` vector.
        """
        distance = np.linalg.norm(self.cube_position(state) - self.cube_position(goal_state))
        return bool(distance <= self.success_threshold)

    def render_state(self, state: np.ndarray) -> np.ndarray:
        """The scene at ``state`` from OGBench's pixel camera.

        Drawn from a separate ``MjData``, so the live simulation is untouched.

        Args:
            state: a :meth:`get_state` vector.

        Returns:
            uint8 ``[H, W, 3]``.
        """
        self._renderer.update_scene(self._set_canvas(state), camera=CAMERA)
        return self._renderer.render()

    def _check_state(self, name: str, value: Any) -> np.ndarray:
        layout = (
            f"[qpos ({self._nq}), qvel ({self.state_dim - self._nq})] array as get_state() returns"
        )
        return self._checked_state(name, value, self.state_dim, layout)

    def _set_live(self, state: np.ndarray) -> None:
        """Resets the simulation (controls, warm start, time) and sets ``state``."""
        mujoco.mj_resetData(self._sim.model, self._sim.data)
        self._sim.set_state(state[: self._nq], state[self._nq :])

    def _sample_state(self) -> np.ndarray:
        """A scene drawn by OGBench's data-collection reset (see the class doc), at rest."""
        mujoco.mj_resetData(self._sim.model, self._sim.data)
        self._sim.initialize_episode()
        return self.get_state()

    # ------------------------------------------------------------------ gym API

    def _observation(self, state: np.ndarray) -> dict[str, np.ndarray]:
        return {
            "pixels": self.render_state(state),
            "proprio": self.proprio(state),
            "goal_pixels": self._goal_pixels.copy(),
            "goal_proprio": self._goal_proprio.copy(),
        }

    def _goal_distance(self, state: np.ndarray) -> float:
        return float(np.linalg.norm(self.cube_position(state) - self.cube_position(self._goal)))

    def _info(self, state: np.ndarray) -> dict[str, Any]:
        return {"success": self.is_success(state, self._goal), "state": state}

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        """Sets (or draws, see the class doc) the start state and the goal state.

        ``options`` may hold ``"state"`` and/or ``"goal_state"`` (:meth:`get_state` vectors,
        float32 accepted: MuJoCo normalises the rounded cube quaternion); a missing one is
        drawn independently, from this env's RNG.

        Args:
            seed: seeds this env's RNG (gymnasium's ``reset(seed=...)``).
            options: may hold ``"state"`` and/or ``"goal_state"`` (see above).

        Returns:
            The observation and the info dict.

        Raises:
            ValueError: for a state of the wrong shape or not finite.
        """
        super().reset(seed=seed)
        self._sim.np_random = self.np_random  # OGBench's scene sampler draws from our RNG
        self._started = True
        options = options or {}
        state, goal = options.get("state"), options.get("goal_state")
        state = self._sample_state() if state is None else self._check_state("state", state)
        goal = self._sample_state() if goal is None else self._check_state("goal_state", goal)
        self._set_live(state)
        self._goal = goal
        self._goal_pixels = self.render_state(goal)
        self._goal_proprio = self.proprio(goal)
        self._steps = 0
        state = self.get_state()
        return self._observation(state), self._info(state)

    def step(
        self, action: np.ndarray
    ) -> tuple[dict[str, np.ndarray], float, bool, bool, dict[str, Any]]:
        """One OGBench step (0.05 s) of the relative action ``clip(action, -1, 1)``.

        Args:
            action: the action (see the class doc).

        Returns:
            The observation, the reward, ``terminated``, ``truncated`` and the info dict.
        """
        self._require_reset()
        self._sim.step(np.clip(np.asarray(action, np.float64).reshape(5), -1.0, 1.0))
        self._steps += 1
        state = self.get_state()
        truncated = self._steps >= self.max_episode_steps
        reward = -self._goal_distance(state)
        return self._observation(state), reward, False, truncated, self._info(state)

    def close(self) -> None:
        self._renderer.close()
        self._sim.close()


class CubeScriptedPusher:
    """Noisy scripted pusher for data collection (a fresh one per episode).

    Repeats: draw a target point for the cube in OGBench's cube sampling area (the push
    direction is from the cube to it); lift the gripper to ``hover`` m, move above a point
    ``standoff`` m behind the cube along that direction, lower it to ``push_height`` and push
    through the cube until it passes the target or after ``push_steps`` steps. An approach
    longer than ``approach_steps`` steps starts over. The gripper is kept closed (a compact
    pusher); the yaw only gets noise. Each action is the noise-free move (norm capped at 1)
    plus Gaussian noise of std ``noise``, clipped to ``[-1, 1]``.

    Reads ``env.unwrapped.get_state()``, ``cube_position``, ``effector_pose`` and ``max_move``.

    Args:
        noise: the std of the Gaussian action noise.
        push_steps: the most steps of one push.
    """

    target_low, target_high = np.array([0.3, -0.3]), np.array([0.55, 0.3])
    standoff = 0.06  # cube half-size 0.02 + finger half-width + margin
    hover = 0.1
    push_height = 0.02
    approach_steps = 40

    def __init__(self, noise: float = 0.2, push_steps: int = 20) -> None:
        self.noise = noise
        self.push_steps = push_steps
        self._target = np.zeros(2)
        self._direction = np.array([1.0, 0.0])
        self._pushing = False
        self._left = 0  # steps left in the phase; 0 starts over

    def _plan(self, cube: np.ndarray, rng: np.random.Generator) -> None:
        self._target = rng.uniform(self.target_low, self.target_high)
        delta = self._target - cube
        norm = float(np.linalg.norm(delta))
        self._direction = delta / norm if norm > 1e-6 else np.array([1.0, 0.0])
        self._pushing, self._left = False, self.approach_steps

    def _waypoint(self, effector: np.ndarray, cube: np.ndarray) -> np.ndarray:
        """Where the effector heads now: up, over the contact point, down, or through the cube."""
        if self._pushing:
            return np.r_[cube + self._direction * self.standoff, self.push_height]
        contact = cube - self._direction * self.standoff
        if np.linalg.norm(contact - effector[:2]) > 0.015:
            if effector[2] < self.hover - 0.02:
                return np.r_[effector[:2], self.hover]
            return np.r_[contact, self.hover]
        if effector[2] > self.push_height + 0.01:
            return np.r_[contact, self.push_height]
        self._pushing, self._left = True, self.push_steps
        return self._waypoint(effector, cube)

    def __call__(self, env: gymnasium.Env, rng: np.random.Generator) -> np.ndarray:
        inner = env.unwrapped
        state = inner.get_state()
        cube = inner.cube_position(state)[:2]
        effector = inner.effector_pose(state)[0]
        passed = self._pushing and float((self._target - cube) @ self._direction) <= 0
        if self._left <= 0 or passed:
            self._plan(cube, rng)
        self._left -= 1
        move = (self._waypoint(effector, cube) - effector) / inner.max_move
        norm = float(np.linalg.norm(move))
        if norm > 1:
            move /= norm
        action = np.r_[move, 0.0, 1.0] + self.noise * rng.standard_normal(5)
        return np.clip(action, -1.0, 1.0).astype(np.float32)
