"""PushT as a goal env: push a T-shaped block to a goal pose given as an image.

Physics is gym-pusht's ``gym_pusht/PushT-v0`` (pymunk, 512 x 512 px arena, y down,
image row = y). Its fixed goal zone and coverage reward are not used: the goal is a
sampled state and success is judged against it as stable-worldmodel's (and DINO-WM's)
``eval_state`` judges it: the joint distance of ``[agent_x, agent_y, block_x, block_y]``
within 20 px and the block angle within pi/9 (``success_block_only=True``, a lenient
criterion, measures the block position alone). Frames are drawn from a state by a separate,
never-stepped copy of gym-pusht's scene, without the green goal-zone overlay and
box-filtered down from 512 px (pygame's ``smoothscale``, which also turns white into 253);
``reference_frames=True`` draws them as stable-worldmodel's PushT (and gym-pusht) does: the
fixed goal zone (a light-green T at (256, 256, pi/4), the same in every frame) under the
agent and block, and OpenCV's bilinear resize.

Physics and the success decision equal stable-worldmodel's PushT for the same state; its
action moves the PD target by ``100 * action`` px unclipped, ours by ``max_delta * action``
(25 px by default) clipped to the walls: ``max_delta=100`` gives its steps away from the walls.

State ``[agent_x, agent_y, block_x, block_y, block_angle]`` (px, px, px, px, rad):
the block position is its *body origin* (the middle of the outer edge of the T's bar),
which is what gym-pusht reads back (``block.position``); the angle is wrapped to
``[0, 2 pi)``. gym-pusht's ``reset_to_state`` instead places the origin at angle 0 and
then rotates about the centre of gravity (so ``(300, 300)`` at angle 0.5 reads back as
``(321.6, 305.5)``); :func:`reset_to_state_arg` converts, so that
``reset(options={"state": env.get_state()})`` reproduces the state.
"""

from __future__ import annotations

import math
import os
from typing import Any

# gym-pusht imports pygame, which prints a banner on import unless told not to.
os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")

import gym_pusht  # noqa: F401  (registers gym_pusht/PushT-v0)
import gymnasium
import numpy as np
import pygame
import pymunk
from gym_pusht.envs.pusht import PushTEnv
from gym_pusht.envs.pymunk_override import DrawOptions
from gymnasium import spaces

from tcwm_rl.envs.goal_base import PixelGoalEnv, check_positive

PUSHT_ENV_ID = "gym_pusht/PushT-v0"
ARENA_SIZE = 512.0
DEFAULT_MAX_DELTA = 25.0
DEFAULT_SUCCESS_DISTANCE = 20.0
DEFAULT_SUCCESS_ANGLE = math.pi / 9

# Agent targets are clipped so that the agent disc (radius 15) stays inside the walls
# (at 5 and 506 px, 2 px thick).
TARGET_LOW, TARGET_HIGH = 22.0, 490.0
# Random starts and goals, as gym-pusht draws them: agent in [50, 450]^2, block in [100, 400]^2.
AGENT_RANGE = (50.0, 450.0)
BLOCK_RANGE = (100.0, 400.0)


def _tee_center_of_gravity() -> np.ndarray:
    body, _ = PushTEnv.add_tee(pymunk.Space(), (0, 0), 0)
    return np.array(body.center_of_gravity, np.float64)


# The T's centre of gravity in body coordinates ((0, 45) px in gym-pusht 0.1.8).
BLOCK_COG = _tee_center_of_gravity()


def wrap_angle(angle: float) -> float:
    """Wraps an angle to ``[-pi, pi)``.

    Args:
        angle: the angle (rad).

    Returns:
        ``angle`` wrapped to ``[-pi, pi)``.
    """
    return (float(angle) + math.pi) % (2 * math.pi) - math.pi


def _rotate(vector: np.ndarray, angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([c * vector[0] - s * vector[1], s * vector[0] + c * vector[1]])


def block_center(state: np.ndarray) -> np.ndarray:
    """World position ``[x, y]`` of the block's centre of gravity in ``state``.

    Args:
        state: ``[agent_x, agent_y, block_x, block_y, block_angle]``.

    Returns:
        The centre of gravity's world ``[x, y]``.
    """
    state = np.asarray(state, np.float64)
    return state[2:4] + _rotate(BLOCK_COG, float(state[4]))


def reset_to_state_arg(state: np.ndarray) -> np.ndarray:
    """gym-pusht's ``reset_to_state`` vector that produces ``state`` (see the module doc).

    gym-pusht sets the block position at angle 0 (centre of gravity at ``p + cog``) and
    then rotates about the centre of gravity, so ``p = centre - cog``.

    Args:
        state: ``[agent_x, agent_y, block_x, block_y, block_angle]``.

    Returns:
        The ``reset_to_state`` vector.
    """
    state = np.asarray(state, np.float64)
    return np.concatenate([state[:2], block_center(state) - BLOCK_COG, state[4:5]])


def goal_errors(
    state: np.ndarray, goal_state: np.ndarray, block_only: bool = False
) -> tuple[float, float]:
    """The position and angle errors of ``state`` to ``goal_state``.

    The distance is that of the stacked agent and block positions ``[agent_x, agent_y,
    block_x, block_y]`` (stable-worldmodel's ``envs/pusht/env.py: eval_state``), or with
    ``block_only`` the block's alone (lenient).

    Args:
        state: ``[agent_x, agent_y, block_x, block_y, block_angle]``.
        goal_state: the goal's, same layout.
        block_only: measure the distance on the block position alone.

    Returns:
        (position distance in px, absolute wrapped angle difference in rad).
    """
    state, goal_state = np.asarray(state, np.float64), np.asarray(goal_state, np.float64)
    start = 2 if block_only else 0
    distance = float(np.linalg.norm(state[start:4] - goal_state[start:4]))
    return distance, abs(wrap_angle(state[4] - goal_state[4]))


class _Canvas:
    """A never-stepped gym-pusht scene (walls, agent, T) that draws any state: without the
    goal zone, box-filtered (ours), or with ``reference`` as gym-pusht's own ``_draw`` and
    ``_get_img`` draw it (goal zone, bilinear resize: stable-worldmodel's frames)."""

    def __init__(self, image_size: int, reference: bool = False):
        self.image_size = image_size
        self.reference = reference
        self._scene = PushTEnv(obs_type="state")
        self._scene._setup()  # builds the space, walls, agent and block (gym-pusht 0.1.8)
        self._screen = pygame.Surface((int(ARENA_SIZE), int(ARENA_SIZE)))

    def draw(self, state: np.ndarray) -> np.ndarray:
        """uint8 ``[H, W, 3]`` frame of ``state``, resized from 512 x 512."""
        scene = self._scene
        scene.agent.position = (float(state[0]), float(state[1]))
        scene.block.angle = float(state[4])  # angle first: the position then sets the origin
        scene.block.position = (float(state[2]), float(state[3]))
        for body in (scene.agent, scene.block):
            scene.space.reindex_shapes_for_body(body)  # refreshes the drawn vertices
        if self.reference:
            return scene._get_img(scene._draw(), self.image_size, self.image_size)
        self._screen.fill((255, 255, 255))
        scene.space.debug_draw(DrawOptions(self._screen))
        small = pygame.transform.smoothscale(self._screen, (self.image_size, self.image_size))
        return pygame.surfarray.array3d(small).transpose(1, 0, 2).copy()


class PushTGoalEnv(PixelGoalEnv):
    """gym-pusht's PushT with a sampled goal pose given as an image.

    Observation (``spaces.Dict``): ``"pixels"`` uint8 ``[H, W, 3]``, ``"proprio"``
    float32 ``[2]`` (agent position / 512, in ``[0, 1]``), ``"goal_pixels"`` uint8
    ``[H, W, 3]`` (the scene at the goal state, agent included), ``"goal_proprio"``
    float32 ``[2]`` (the goal's agent position / 512).
    Action: float32 ``[2]`` in ``[-1, 1]``, a *relative* move: gym-pusht's PD target
    is ``agent + action * max_delta`` px, clipped to ``[22, 490]`` px (the agent disc stays
    inside the walls). Each step is one
    gym-pusht step (0.1 s, 10 physics steps).
    Reward: ``-(distance / success_distance + angle error / success_angle)``.
    ``terminated`` is always False; ``truncated`` after ``max_episode_steps`` steps.
    ``info``: ``"success"`` (:meth:`is_success` against the goal) and ``"state"``.

    Args:
        image_size: rendered height = width (>= 8).
        max_delta: PD target offset in px at full action.
        success_distance: agent-and-block position error counted as success, px.
        success_angle: block angle error counted as success, rad.
        success_block_only: a lenient criterion: measure ``success_distance`` on the block
            position alone, not on the stacked agent and block positions as
            stable-worldmodel's ``eval_state`` does (see :func:`goal_errors`).
        reference_frames: draw frames as stable-worldmodel's PushT does (the fixed goal zone,
            bilinear resize; see the module doc); the default is ours (no goal zone, box filter).
        max_episode_steps: steps before ``truncated``.
        render_mode: ``"rgb_array"`` or None.

    Raises:
        ValueError: on a bad argument; the message names it and a valid value.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(
        self,
        image_size: int = 64,
        max_delta: float = DEFAULT_MAX_DELTA,
        success_distance: float = DEFAULT_SUCCESS_DISTANCE,
        success_angle: float = DEFAULT_SUCCESS_ANGLE,
        success_block_only: bool = False,
        reference_frames: bool = False,
        max_episode_steps: int = 100,
        render_mode: str | None = "rgb_array",
    ):
        position = spaces.Box(0.0, 1.0, (2,), np.float32)
        self._init_goal_env(image_size, max_episode_steps, render_mode, position, action_dim=2)
        check_positive("max_delta", max_delta, DEFAULT_MAX_DELTA)
        check_positive("success_distance", success_distance, DEFAULT_SUCCESS_DISTANCE)
        check_positive("success_angle", success_angle, round(DEFAULT_SUCCESS_ANGLE, 4))
        self.max_delta = float(max_delta)
        self.success_distance = float(success_distance)
        self.success_angle = float(success_angle)
        self.success_block_only = bool(success_block_only)

        self._pusht: PushTEnv = gymnasium.make(PUSHT_ENV_ID, obs_type="state").unwrapped
        self._canvas = _Canvas(self.image_size, reference=bool(reference_frames))
        self._goal = np.zeros(5)

    # ------------------------------------------------------------------ state

    def get_state(self) -> np.ndarray:
        """``[agent_x, agent_y, block_x, block_y, block_angle]`` (float64; see module doc)."""
        self._require_reset()
        agent, block = self._pusht.agent, self._pusht.block
        angle = block.angle % (2 * math.pi)
        return np.array([*agent.position, *block.position, angle], np.float64)

    @staticmethod
    def is_success(
        state: np.ndarray,
        goal_state: np.ndarray,
        distance: float = DEFAULT_SUCCESS_DISTANCE,
        angle: float = DEFAULT_SUCCESS_ANGLE,
        block_only: bool = False,
    ) -> bool:
        """Whether ``state`` reaches ``goal_state`` (stable-worldmodel's ``eval_state``).

        True if the stacked agent and block positions are strictly within ``distance`` px
        and the block angle within ``angle`` rad of the goal's.
        Pass ``env.success_distance``, ``env.success_angle``, ``env.success_block_only``
        for an env built with other settings.

        Args:
            state: a :meth:`get_state` vector.
            goal_state: the goal's :meth:`get_state` vector.
            distance: the position error counted as success (px).
            angle: the block angle error counted as success (rad).
            block_only: the block position alone, see :func:`goal_errors`.

        Returns:
            True on success.
        """
        position_error, angle_error = goal_errors(state, goal_state, block_only)
        return position_error < distance and angle_error < angle

    def render_state(self, state: np.ndarray) -> np.ndarray:
        """The scene at ``state`` (no goal overlay).

        Args:
            state: a :meth:`get_state` vector.

        Returns:
            uint8 ``[H, W, 3]``.
        """
        return self._canvas.draw(np.asarray(state, np.float64))

    def _check_state(self, name: str, value: Any) -> np.ndarray:
        layout = (
            "[agent_x, agent_y, block_x, block_y, block_angle] array (px, px, px, px, rad), "
            "or stable-worldmodel's 7 values (those, then the agent's velocity in px/s)"
        )
        return self._checked_state(name, value, 7 if np.size(value) == 7 else 5, layout)

    def _sample_state(self) -> np.ndarray:
        rng = self.np_random
        return np.array(
            [
                *rng.uniform(*AGENT_RANGE, 2),
                *rng.uniform(*BLOCK_RANGE, 2),
                rng.uniform(0, 2 * math.pi),
            ]
        )

    # ------------------------------------------------------------------ gym API

    def _observation(self) -> dict[str, np.ndarray]:
        state = self.get_state()
        return {
            "pixels": self.render_state(state),
            "proprio": (state[:2] / ARENA_SIZE).astype(np.float32),
            "goal_pixels": self._goal_pixels.copy(),
            "goal_proprio": (self._goal[:2] / ARENA_SIZE).astype(np.float32),
        }

    def _info(self, state: np.ndarray) -> dict[str, Any]:
        success = self.is_success(
            state, self._goal, self.success_distance, self.success_angle, self.success_block_only
        )
        return {"success": success, "state": state}

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        """Sets (or draws, as gym-pusht does) the start state and the goal state.

        ``options`` may hold ``"state"`` and/or ``"goal_state"`` (5-vectors, float32
        accepted, or stable-worldmodel's 7-vectors with the agent velocity appended, as its
        datasets store them); a missing one is drawn independently. The start goes through
        gym-pusht's ``reset_to_state``, whose physics step pushes an overlapping block out of
        the agent; a 7-vector's agent then moves at its velocity for one physics step (0.01 s)
        and keeps it, as stable-worldmodel's ``_set_state`` does. A goal's velocity is ignored.

        Args:
            seed: seeds this env's RNG (gymnasium's ``reset(seed=...)``).
            options: may hold ``"state"`` and/or ``"goal_state"`` (see above).

        Returns:
            The observation and the info dict.

        Raises:
            ValueError: for a state of the wrong shape or not finite (positions are not
                range-checked: a block pushed hard can end up slightly inside a wall).
        """
        super().reset(seed=seed)
        options = options or {}
        state, goal = options.get("state"), options.get("goal_state")
        state = self._sample_state() if state is None else self._check_state("state", state)
        goal = self._sample_state() if goal is None else self._check_state("goal_state", goal)
        self._pusht.reset(options={"reset_to_state": reset_to_state_arg(state[:5])})
        if len(state) == 7:  # as stable-worldmodel's _set_state: one physics step at that velocity
            self._pusht.agent.velocity = (float(state[5]), float(state[6]))
            self._pusht.space.step(self._pusht.dt)
        self._started = True
        self._goal = goal[:5]
        self._goal_pixels = self.render_state(goal)
        self._steps = 0
        return self._observation(), self._info(self.get_state())

    def step(
        self, action: np.ndarray
    ) -> tuple[dict[str, np.ndarray], float, bool, bool, dict[str, Any]]:
        """Moves gym-pusht's PD target to ``agent + clip(action, -1, 1) * max_delta``.

        Args:
            action: the action (see the class doc).

        Returns:
            The observation, the reward, ``terminated``, ``truncated`` and the info dict.
        """
        self._require_reset()
        move = np.clip(np.asarray(action, np.float64).reshape(2), -1.0, 1.0) * self.max_delta
        target = np.clip(np.asarray(self._pusht.agent.position) + move, TARGET_LOW, TARGET_HIGH)
        self._pusht.step(target)
        self._steps += 1
        state = self.get_state()
        position_error, angle_error = goal_errors(state, self._goal, self.success_block_only)
        reward = -(position_error / self.success_distance + angle_error / self.success_angle)
        truncated = self._steps >= self.max_episode_steps
        return self._observation(), reward, False, truncated, self._info(state)

    def close(self) -> None:
        self._pusht.close()


class PushTScriptedPolicy:
    """Noisy scripted pusher for data collection (a fresh one per episode).

    Repeats: draw a target point for the block's centre of gravity in the middle of the
    arena (the push direction is from the centre to it) and a sideways aim offset; go to
    a contact point ``standoff`` px behind the block along that direction, detouring
    around the block when the straight way passes it closer than ``clearance``; then
    push, heading for the block's centre shifted sideways by the offset (which turns the
    T), until the centre passes the target or after ``push_steps`` steps. An approach
    longer than ``approach_steps`` steps starts over. Each action is the noise-free
    heading (norm capped at 1) plus Gaussian noise of std ``noise``, clipped to ``[-1, 1]``.

    Reads ``env.unwrapped.get_state()`` and ``env.unwrapped.max_delta``.

    Args:
        noise: the std of the Gaussian action noise.
        push_steps: the most steps of one push.
    """

    standoff = 100.0  # > the T's reach from its centre of gravity (~77 px) + the agent radius
    clearance = 110.0
    target_range = (150.0, 362.0)
    max_offset = 30.0
    approach_steps = 40

    def __init__(self, noise: float = 0.2, push_steps: int = 30) -> None:
        self.noise = noise
        self.push_steps = push_steps
        self._target = np.zeros(2)
        self._direction = np.array([1.0, 0.0])
        self._offset = 0.0
        self._pushing = False
        self._left = 0  # steps left in the phase; 0 starts over

    def _plan(self, centre: np.ndarray, rng: np.random.Generator) -> None:
        self._target = rng.uniform(*self.target_range, 2)
        delta = self._target - centre
        norm = float(np.linalg.norm(delta))
        self._direction = delta / norm if norm > 1e-6 else np.array([1.0, 0.0])
        self._offset = float(rng.uniform(-self.max_offset, self.max_offset))
        self._pushing, self._left = False, self.approach_steps

    def _approach_waypoint(self, agent: np.ndarray, centre: np.ndarray) -> np.ndarray:
        """The contact point, or a point ``clearance`` beside the block if the way passes it."""
        contact = np.clip(centre - self._direction * self.standoff, TARGET_LOW, TARGET_HIGH)
        way = contact - agent
        length2 = float(way @ way)
        t = 0.0 if length2 < 1e-9 else float(np.clip((centre - agent) @ way / length2, 0, 1))
        side = agent + t * way - centre
        if np.linalg.norm(side) >= self.clearance or length2 < 20.0**2:
            return contact
        if np.linalg.norm(side) < 1e-6:
            side = np.array([-way[1], way[0]])
        return centre + side / np.linalg.norm(side) * self.clearance

    def _heading(self, agent: np.ndarray, centre: np.ndarray, max_delta: float) -> np.ndarray:
        """Noise-free action: towards the approach waypoint, or at full speed into the block."""
        if not self._pushing:
            waypoint = self._approach_waypoint(agent, centre)
            if np.linalg.norm(waypoint - agent) >= 15.0:
                return (waypoint - agent) / max_delta
            self._pushing, self._left = True, self.push_steps
        side = np.array([-self._direction[1], self._direction[0]])
        aim = centre + side * self._offset - agent
        return aim / max(float(np.linalg.norm(aim)), 1e-6)

    def __call__(self, env: gymnasium.Env, rng: np.random.Generator) -> np.ndarray:
        inner = env.unwrapped
        state = inner.get_state()
        agent, centre = state[:2], block_center(state)
        passed = self._pushing and float((self._target - centre) @ self._direction) <= 0
        if self._left <= 0 or passed:
            self._plan(centre, rng)
        self._left -= 1
        action = self._heading(agent, centre, inner.max_delta)
        norm = float(np.linalg.norm(action))
        if norm > 1:
            action /= norm
        action = action + self.noise * rng.standard_normal(2)
        return np.clip(action, -1.0, 1.0).astype(np.float32)
