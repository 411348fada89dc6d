"""TwoRoom: a goal-conditioned point agent in two rooms joined by a door.

The arena is the unit square ``[0, 1]^2`` (y up; image row 0 is y = 1) split by a
vertical wall with a door gap. Rendering is plain numpy (a precomputed background
plus a disc), so thousands of steps per second at 64 x 64. The goal is given as a
position and as an image of the scene with the agent at the goal (no goal marker is
drawn): the setting of planning to a goal image.

Success is stable-worldmodel's (LeWM's) TwoRoom criterion, the agent strictly within 16 px
of the goal in its 224 px frame (``envs/two_room/env.py: TwoRoomEnv.step``), here as the same
fraction of the frame: a radius of 16 / 224 = 0.0714 of the unit square, which the frame
spans. The reference's arena is otherwise another one (borders, a thicker wall, a door near
the top, a Gaussian dot for the agent, 5 px steps), so only the criterion is shared. The rows
measured before used ``success_radius=LENIENT_SUCCESS_RADIUS`` (0.08).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from gymnasium import spaces

from tcwm_rl.envs.goal_base import PixelGoalEnv, check_positive

DEFAULT_MAX_SPEED = 0.05
# stable-worldmodel's 16 px of its 224 px frame, as a fraction of the frame (the unit square).
REFERENCE_FRAME_PX = 224.0
DEFAULT_SUCCESS_RADIUS = 16.0 / REFERENCE_FRAME_PX
# The radius every TwoRoom result before the reference criterion was measured with (lenient).
LENIENT_SUCCESS_RADIUS = 0.08

BACKGROUND_RGB = (235, 235, 228)
WALL_RGB = (45, 45, 55)
AGENT_RGB = (215, 50, 45)

# Distance of the expert's door waypoints from the wall faces.
_DOOR_OFFSET = 0.05


@dataclass(frozen=True)
class TwoRoomGeometry:
    """Wall and door of the arena.

    The wall is the open band ``wall_lo < x < wall_hi`` except the closed door
    ``door_lo <= y <= door_hi``; the wall faces themselves are free space.

    Args:
        wall_x: x of the wall band's centre.
        wall_thickness: width of the wall band, in (0, 1).
        door_y: y of the door's centre.
        door_height: height of the door, in (0, 1].

    Raises:
        ValueError: if the wall band or the door does not fit in ``[0, 1]``.
    """

    wall_x: float = 0.5
    wall_thickness: float = 0.04
    door_y: float = 0.5
    door_height: float = 0.2

    def __post_init__(self) -> None:
        if not 0 < self.wall_thickness < 1:
            raise ValueError(
                f"wall_thickness must be in (0, 1) (e.g. the default 0.04), got {self.wall_thickness!r}"
            )
        if not (self.wall_lo > 0 and self.wall_hi < 1):
            raise ValueError(
                f"wall_x={self.wall_x!r} with wall_thickness={self.wall_thickness!r} puts the wall "
                "outside the arena: need 0 < wall_x - wall_thickness / 2 and "
                "wall_x + wall_thickness / 2 < 1 (e.g. wall_x=0.5)"
            )
        if not 0 < self.door_height <= 1:
            raise ValueError(
                f"door_height must be in (0, 1] (the arena is 1 high; default 0.2), got {self.door_height!r}"
            )
        if not (self.door_lo >= 0 and self.door_hi <= 1):
            raise ValueError(
                f"door_y={self.door_y!r} with door_height={self.door_height!r} puts the door outside "
                f"the arena: door_y must be in [{self.door_height / 2}, {1 - self.door_height / 2}]"
            )

    @property
    def wall_lo(self) -> float:
        return self.wall_x - self.wall_thickness / 2

    @property
    def wall_hi(self) -> float:
        return self.wall_x + self.wall_thickness / 2

    @property
    def door_lo(self) -> float:
        return self.door_y - self.door_height / 2

    @property
    def door_hi(self) -> float:
        return self.door_y + self.door_height / 2

    def in_wall(self, pos: np.ndarray) -> bool:
        """True if the position ``[x, y]`` is inside the wall (not the door).

        Args:
            pos: the position ``[x, y]``.
        """
        x, y = float(pos[0]), float(pos[1])
        return self.wall_lo < x < self.wall_hi and not self.door_lo <= y <= self.door_hi

    def snap_free(self, pos: np.ndarray, tol: float = 1e-5) -> np.ndarray:
        """Snaps a position just inside the wall onto the nearest wall face or door edge.

        A face position stored as float32 rounds into the wall.

        Args:
            pos: the position ``[x, y]``.
            tol: how far inside the wall ``pos`` may lie to be moved.

        Returns:
            ``pos`` moved onto the nearest wall face or door edge when it lies inside the wall
            by less than ``tol``, else ``pos``.
        """
        if not self.in_wall(pos):
            return pos
        x, y = float(pos[0]), float(pos[1])
        for face in (self.wall_lo, self.wall_hi):
            if abs(x - face) < tol:
                return np.array([face, y])
        for edge in (self.door_lo, self.door_hi):
            if abs(y - edge) < tol:
                return np.array([x, edge])
        return pos

    def room(self, pos: np.ndarray) -> int:
        """The room of a position (split at ``wall_x``).

        Args:
            pos: the position ``[x, y]``.

        Returns:
            -1 for the left room, +1 for the right one.
        """
        return -1 if float(pos[0]) < self.wall_x else 1

    def side(self, pos: np.ndarray) -> int:
        """The side of the wall band a position is on.

        Args:
            pos: the position ``[x, y]``.

        Returns:
            -1 left of the wall band, +1 right of it, 0 inside it (in the door).
        """
        x = float(pos[0])
        if x <= self.wall_lo:
            return -1
        return 1 if x >= self.wall_hi else 0

    def crosses_wall(self, start: np.ndarray, end: np.ndarray) -> bool:
        """True if the segment ``start -> end`` passes through the wall.

        Args:
            start: the segment's start ``[x, y]``.
            end: the segment's end ``[x, y]``.
        """
        (x0, y0), (x1, y1) = start, end
        dx = x1 - x0
        if dx == 0:
            if not self.wall_lo < x0 < self.wall_hi:
                return False
            ya, yb = y0, y1
        else:
            ta, tb = sorted(((self.wall_lo - x0) / dx, (self.wall_hi - x0) / dx))
            ta, tb = max(ta, 0.0), min(tb, 1.0)
            if ta >= tb:
                return False
            ya, yb = y0 + ta * (y1 - y0), y0 + tb * (y1 - y0)
        return not (self.door_lo <= min(ya, yb) and max(ya, yb) <= self.door_hi)

    def blocked_move(self, start: np.ndarray, end: np.ndarray) -> np.ndarray:
        """Where a move ``start -> end`` stops.

        A move through the wall keeps its y and stops its x at the wall face on
        the start's side; from inside the door, y is clipped to the door instead.

        Args:
            start: the position ``[x, y]`` the move starts from.
            end: the position ``[x, y]`` the move heads for.

        Returns:
            The position ``[x, y]`` where the move stops.
        """
        if not self.crosses_wall(start, end):
            return end
        side = self.side(start)
        if side == 0:
            return np.array([end[0], np.clip(end[1], self.door_lo, self.door_hi)])
        return np.array([self.wall_lo if side < 0 else self.wall_hi, end[1]])

    def sample_in_room(self, room: int, rng: np.random.Generator) -> np.ndarray:
        """A uniform position in room ``room``, outside the wall band.

        Args:
            room: -1 left, +1 right.
            rng: the random generator.

        Returns:
            The position ``[x, y]``.
        """
        low, high = (0.0, self.wall_lo) if room < 0 else (self.wall_hi, 1.0)
        return np.array([rng.uniform(low, high), rng.uniform(0.0, 1.0)])

    def sample_free(self, rng: np.random.Generator) -> np.ndarray:
        """A uniform position in free space outside the wall band (rooms by area).

        Args:
            rng: the random generator.

        Returns:
            The position ``[x, y]``.
        """
        left_share = self.wall_lo / (1 - self.wall_thickness)
        return self.sample_in_room(-1 if rng.uniform() < left_share else 1, rng)


DEFAULT_GEOMETRY = TwoRoomGeometry()


class TwoRoomEnv(PixelGoalEnv):
    """Point agent in two rooms; reach a goal position given as an image.

    Observation (``spaces.Dict``): ``"pixels"`` uint8 ``[H, W, 3]``, ``"proprio"``
    float32 ``[2]`` (agent position), ``"goal_pixels"`` uint8 ``[H, W, 3]`` (the
    scene with the agent at the goal), ``"goal_proprio"`` float32 ``[2]``.
    Action: float32 ``[2]`` velocity in ``[-1, 1]``; the agent moves by
    ``action * max_speed``, clipped to the arena and stopped by the wall.
    Reward: minus the distance to the goal. ``terminated`` is always False;
    ``truncated`` after ``max_episode_steps`` steps. ``info``: ``"success"``
    (distance < ``success_radius``) and ``"state"`` (position copy).

    Args:
        image_size: rendered height = width (>= 8).
        max_speed: displacement per step at full action.
        success_radius: goal distance counted as success (the reference's 16 / 224 by
            default; ``LENIENT_SUCCESS_RADIUS``, 0.08, is the old, lenient one).
        max_episode_steps: steps before ``truncated``.
        cross_room_prob: probability that a reset draws start and goal in
            different rooms.
        agent_radius: radius of the drawn disc (rendering only; the agent is a point).
        wall_x: see :class:`TwoRoomGeometry`.
        wall_thickness: see :class:`TwoRoomGeometry`.
        door_y: see :class:`TwoRoomGeometry`.
        door_height: see :class:`TwoRoomGeometry`.
        render_mode: ``"rgb_array"`` or None.

    Raises:
        ValueError: on a bad argument; the message names it and a valid value.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 20}

    def __init__(
        self,
        image_size: int = 64,
        max_speed: float = DEFAULT_MAX_SPEED,
        success_radius: float = DEFAULT_SUCCESS_RADIUS,
        max_episode_steps: int = 100,
        cross_room_prob: float = 0.5,
        agent_radius: float = 0.05,
        wall_x: float = 0.5,
        wall_thickness: float = 0.04,
        door_y: float = 0.5,
        door_height: float = 0.2,
        render_mode: str | None = "rgb_array",
    ):
        position = spaces.Box(0.0, 1.0, (2,), np.float32)
        self._init_goal_env(image_size, max_episode_steps, render_mode, position, action_dim=2)
        check_positive("max_speed", max_speed, DEFAULT_MAX_SPEED)
        check_positive("success_radius", success_radius, round(DEFAULT_SUCCESS_RADIUS, 4))
        check_positive("agent_radius", agent_radius, 0.05)
        if not 0 <= cross_room_prob <= 1:
            raise ValueError(
                f"cross_room_prob must be in [0, 1] (e.g. 0.5), got {cross_room_prob!r}"
            )
        self.geometry = TwoRoomGeometry(wall_x, wall_thickness, door_y, door_height)
        self.max_speed = float(max_speed)
        self.success_radius = float(success_radius)
        self.cross_room_prob = float(cross_room_prob)
        self.agent_radius = float(agent_radius)

        # Pixel centres in arena coordinates (x right, y up).
        size = self.image_size
        self._xs = (np.arange(size) + 0.5) / size
        self._ys = 1.0 - (np.arange(size) + 0.5) / size
        self._background = self._render_background()
        self._pos = np.zeros(2)
        self._goal = np.zeros(2)
        self._goal_pixels = self._background

    # ------------------------------------------------------------------ rendering

    def _render_background(self) -> np.ndarray:
        """Background with the wall; a column is wall if it overlaps the wall band."""
        g, size = self.geometry, self.image_size
        cols = np.arange(size)
        wall_cols = ((cols + 1) / size > g.wall_lo) & (cols / size < g.wall_hi)
        wall_rows = (self._ys < g.door_lo) | (self._ys > g.door_hi)
        image = np.empty((size, size, 3), np.uint8)
        image[:] = BACKGROUND_RGB
        image[wall_rows[:, None] & wall_cols[None, :]] = WALL_RGB
        return image

    def render_state(self, state: np.ndarray) -> np.ndarray:
        """The scene with the agent at ``state``.

        Args:
            state: the agent position ``[x, y]``.

        Returns:
            uint8 ``[H, W, 3]``.
        """
        x, y = float(state[0]), float(state[1])
        size, r = self.image_size, self.agent_radius
        image = self._background.copy()
        c0, c1 = max(0, int((x - r) * size)), min(size, int((x + r) * size) + 1)
        r0, r1 = max(0, int((1 - y - r) * size)), min(size, int((1 - y + r) * size) + 1)
        if c0 < c1 and r0 < r1:
            dx2 = (self._xs[c0:c1] - x) ** 2
            dy2 = (self._ys[r0:r1] - y) ** 2
            image[r0:r1, c0:c1][dy2[:, None] + dx2[None, :] <= r * r] = AGENT_RGB
        return image

    # ------------------------------------------------------------------ state

    def get_state(self) -> np.ndarray:
        """Copy of the agent position ``[x, y]`` (float64)."""
        self._require_reset()
        return self._pos.copy()

    @staticmethod
    def is_success(
        state: np.ndarray, goal_state: np.ndarray, radius: float = DEFAULT_SUCCESS_RADIUS
    ) -> bool:
        """True if ``state`` is strictly within ``radius`` of ``goal_state``.

        Pass ``radius=env.success_radius`` for an env built with a non-default one.

        Args:
            state: the agent position ``[x, y]``.
            goal_state: the goal position ``[x, y]``.
            radius: the success radius.

        Returns:
            True on success.
        """
        diff = np.asarray(state, np.float64)[:2] - np.asarray(goal_state, np.float64)[:2]
        return bool(np.hypot(diff[0], diff[1]) < radius)

    def _check_position(self, name: str, value: Any) -> np.ndarray:
        pos = np.asarray(value, np.float64)
        if pos.shape != (2,) or not np.all((pos >= 0) & (pos <= 1)):
            raise ValueError(
                f"options[{name!r}] must be an [x, y] array in [0, 1]^2, got {value!r}"
            )
        pos = self.geometry.snap_free(pos)
        if self.geometry.in_wall(pos):
            g = self.geometry
            raise ValueError(
                f"options[{name!r}]={pos.tolist()} is inside the wall ({g.wall_lo} < x < {g.wall_hi} "
                f"outside the door {g.door_lo} <= y <= {g.door_hi}); use x <= {g.wall_lo}, "
                f"x >= {g.wall_hi}, or a y in the door"
            )
        return pos

    def _draw_near(self, anchor: np.ndarray) -> np.ndarray:
        """A position in the other room than ``anchor`` w.p. ``cross_room_prob``, else the same."""
        room = self.geometry.room(anchor)
        if self.np_random.uniform() < self.cross_room_prob:
            room = -room
        return self.geometry.sample_in_room(room, self.np_random)

    # ------------------------------------------------------------------ gym API

    def _observation(self) -> dict[str, np.ndarray]:
        pos = self._pos
        return {
            "pixels": self.render_state(pos),
            "proprio": pos.astype(np.float32),
            "goal_pixels": self._goal_pixels.copy(),
            "goal_proprio": self._goal.astype(np.float32),
        }

    def _info(self) -> dict[str, Any]:
        pos = self._pos
        return {
            "success": self.is_success(pos, self._goal, self.success_radius),
            "state": pos.copy(),
        }

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        """Draws (or sets) start and goal.

        ``options`` may hold ``"state"`` and/or ``"goal_state"`` (``[x, y]``); a
        missing one is drawn (in the other room w.p. ``cross_room_prob``).

        Args:
            seed: seeds this env's RNG (gymnasium's ``reset(seed=...)``).
            options: may hold ``"state"`` and/or ``"goal_state"`` (see above).

        Returns:
            The observation and the info dict.

        Raises:
            ValueError: for a given position outside ``[0, 1]^2`` or inside the wall.
        """
        super().reset(seed=seed)
        options = options or {}
        state = options.get("state")
        goal = options.get("goal_state")
        state = None if state is None else self._check_position("state", state)
        goal = None if goal is None else self._check_position("goal_state", goal)
        if state is None and goal is None:
            state = self.geometry.sample_free(self.np_random)
        if goal is None:
            goal = self._draw_near(state)
        elif state is None:
            state = self._draw_near(goal)
        self._pos, self._goal, self._started = state, goal, True
        self._goal_pixels = self.render_state(goal)
        self._steps = 0
        return self._observation(), self._info()

    def step(
        self, action: np.ndarray
    ) -> tuple[dict[str, np.ndarray], float, bool, bool, dict[str, Any]]:
        """Moves the agent by ``clip(action, -1, 1) * max_speed`` (arena- and wall-limited).

        Args:
            action: the action (see the class doc).

        Returns:
            The observation, the reward, ``terminated``, ``truncated`` and the info dict.
        """
        self._require_reset()
        pos = self._pos
        velocity = np.clip(np.asarray(action, np.float64).reshape(2), -1.0, 1.0)
        target = np.clip(pos + velocity * self.max_speed, 0.0, 1.0)
        self._pos = self.geometry.blocked_move(pos, target)
        self._steps += 1
        reward = -float(np.hypot(*(self._pos - self._goal)))
        truncated = self._steps >= self.max_episode_steps
        return self._observation(), reward, False, truncated, self._info()


def _expert_waypoint(state: np.ndarray, goal: np.ndarray, geometry: TwoRoomGeometry) -> np.ndarray:
    """The goal if the agent is in its room, else a point before / after the door."""
    goal_room = geometry.room(goal)
    side = geometry.side(state)
    if side == goal_room:
        return goal
    half = geometry.wall_thickness / 2
    door_exit = np.array([geometry.wall_x + goal_room * (half + _DOOR_OFFSET), geometry.door_y])
    if side == 0:
        return door_exit
    face_distance = side * (state[0] - geometry.wall_x) - half
    at_door = (
        face_distance <= 1.5 * _DOOR_OFFSET
        and abs(state[1] - geometry.door_y) <= geometry.door_height / 4
    )
    if at_door:
        return door_exit
    return np.array([geometry.wall_x + side * (half + _DOOR_OFFSET), geometry.door_y])


def tworoom_expert(
    state: np.ndarray,
    goal: np.ndarray,
    rng: np.random.Generator,
    noise: float = 0.3,
    max_speed: float = DEFAULT_MAX_SPEED,
    geometry: TwoRoomGeometry = DEFAULT_GEOMETRY,
) -> np.ndarray:
    """Scripted noisy expert action (float32 ``[2]`` in ``[-1, 1]``) for data collection.

    In the goal's room it heads straight for the goal; otherwise for a waypoint
    just before the door (on its own side), then for one just past it. The action
    reaches the waypoint in one step if it can (norm saturating at 1), plus
    Gaussian noise of std ``noise``, clipped to ``[-1, 1]``.

    Args:
        state: the agent position ``[x, y]``.
        goal: the goal position ``[x, y]``.
        rng: the random generator of the noise.
        noise: the std of the Gaussian noise.
        max_speed: the env's displacement per step at full action.
        geometry: the arena's wall and door.

    Returns:
        The action, float32 ``[2]`` in ``[-1, 1]``.
    """
    state = np.asarray(state, np.float64)
    waypoint = _expert_waypoint(state, np.asarray(goal, np.float64), geometry)
    return straight_action(state, waypoint, rng, noise, max_speed)


def straight_action(
    state: np.ndarray,
    target: np.ndarray,
    rng: np.random.Generator,
    noise: float = 0.3,
    max_speed: float = DEFAULT_MAX_SPEED,
) -> np.ndarray:
    """Noisy action (float32 ``[2]`` in ``[-1, 1]``) straight at ``target``, wall or not.

    It reaches the target in one step if it can (norm saturating at 1), plus Gaussian noise of
    std ``noise``, clipped to ``[-1, 1]``.

    Args:
        state: the agent position ``[x, y]``.
        target: the position ``[x, y]`` to head for.
        rng: the random generator of the noise.
        noise: the std of the Gaussian noise.
        max_speed: the env's displacement per step at full action.

    Returns:
        The action, float32 ``[2]`` in ``[-1, 1]``.
    """
    action = (np.asarray(target, np.float64) - np.asarray(state, np.float64)) / max_speed
    norm = float(np.linalg.norm(action))
    if norm > 1:
        action /= norm
    action = action + noise * rng.standard_normal(2)
    return np.clip(action, -1.0, 1.0).astype(np.float32)
