"""Parity of the goal envs with stable-worldmodel 0.1.1's (LeWM's reference) envs.

For PushT, TwoRoom, Reacher and Cube the same states are set in ours and in the reference's
env (as its evaluation sets them: ``_set_state`` / ``set_state`` and the goal setters named in
its ``scripts/plan/config/*.yaml``), and the success decisions are compared over random and
boundary pairs; where the frames can match they are compared at the same size. What cannot
match, and why, is in docs/lewm.md ("Env parity"). The reference's env modules are loaded
from their files without running the package's ``__init__`` (which imports its whole
dependency set); every test skips cleanly when the reference or a module it imports is absent
(``pip install --no-deps stable-worldmodel==0.1.1 loguru``).
"""

from __future__ import annotations

import importlib
import importlib.util
import math
import os
import sys
import types
from collections.abc import Iterator
from types import ModuleType

import numpy as np
import pytest

from tcwm_rl.envs.tworoom import LENIENT_SUCCESS_RADIUS, REFERENCE_FRAME_PX, TwoRoomEnv

REFERENCE = "stable_worldmodel"


def _reference(module: str) -> ModuleType:
    """stable-worldmodel's ``module`` (e.g. ``"envs.pusht.env"``), imported from its file with
    its parent packages as empty stubs; skips when the reference or one of its imports is
    missing."""
    spec = importlib.util.find_spec(REFERENCE)
    if spec is None or not spec.submodule_search_locations:
        pytest.skip(
            "stable-worldmodel 0.1.1 is not installed "
            "(pip install --no-deps stable-worldmodel==0.1.1 loguru)"
        )
    root = next(iter(spec.submodule_search_locations))
    saved = {k: v for k, v in sys.modules.items() if k.split(".")[0] == REFERENCE}
    parts = module.split(".")
    stubs = {}
    for depth in range(len(parts)):  # the package and every parent of the module
        name = ".".join([REFERENCE, *parts[:depth]])
        stubs[name] = types.ModuleType(name)
        stubs[name].__path__ = [os.path.join(root, *parts[:depth])]
    sys.modules.update(stubs)
    try:
        # spaces.py calls swm.utils.get_in through the package at run time
        stubs[REFERENCE].utils = importlib.import_module(f"{REFERENCE}.utils")
        return importlib.import_module(f"{REFERENCE}.{module}")
    except ImportError as error:
        pytest.skip(f"stable-worldmodel's {module} needs {error.name}, which is not installed")
    finally:
        for key in [k for k in sys.modules if k.split(".")[0] == REFERENCE]:
            del sys.modules[key]
        sys.modules.update(saved)


def _directions(rng: np.random.Generator, n: int, dim: int) -> np.ndarray:
    """``n`` random unit vectors in ``dim`` dimensions."""
    v = rng.standard_normal((n, dim))
    return v / np.linalg.norm(v, axis=1, keepdims=True)


# ---------------------------------------------------------------------------- PushT


def _on_collision(self, collision_type_a=None, collision_type_b=None, post_solve=None, **_):
    """pymunk 7's ``Space.on_collision`` (the reference's ``_setup`` calls it) on pymunk 6,
    which gym-pusht needs: the same ``post_solve(arbiter, space, data)`` callback through
    ``add_collision_handler``. The reference only counts contacts with it."""
    handler = self.add_collision_handler(collision_type_a, collision_type_b)
    if post_solve is not None:
        handler.post_solve = post_solve


@pytest.fixture(scope="module")
def pusht() -> ModuleType:
    """Our ``tcwm_rl.envs.pusht`` (skips without gym-pusht)."""
    pytest.importorskip("gym_pusht")
    return importlib.import_module("tcwm_rl.envs.pusht")


@pytest.fixture(scope="module")
def reference_pusht(pusht) -> Iterator[type]:
    """The reference's ``PushT`` class, usable for the module's tests on pymunk 6 or 7."""
    pymunk = pytest.importorskip("pymunk")
    module = _reference("envs.pusht.env")
    with pytest.MonkeyPatch.context() as patch:
        if not hasattr(pymunk.Space, "on_collision"):
            patch.setattr(pymunk.Space, "on_collision", _on_collision, raising=False)
        yield module.PushT


def _pusht_states(rng: np.random.Generator, n: int) -> np.ndarray:
    """States drawn as both envs draw them: agent in [50, 450]^2, block in [100, 400]^2."""
    return np.column_stack(
        [
            rng.uniform(50, 450, (n, 2)),
            rng.uniform(100, 400, (n, 2)),
            rng.uniform(0, 2 * math.pi, n),
        ]
    )


def _pusht_pairs(rng: np.random.Generator, angle_limit: float) -> tuple[np.ndarray, np.ndarray]:
    """(states, goals): goals near the states (position errors up to 40 px, angle errors up to
    0.7 rad) and on both sides of the 20 px and ``angle_limit`` boundaries, angles wrapping
    across 0."""
    n = 300
    states = _pusht_states(rng, n)
    position = _directions(rng, n, 4) * rng.uniform(0, 40, (n, 1))
    angle = rng.uniform(-0.7, 0.7, n)
    boundary = rng.choice([-1e-6, 1e-6], (n, 2))
    position[:100] *= (20 + boundary[:100, :1]) / np.linalg.norm(
        position[:100], axis=1, keepdims=True
    )
    angle[100:200] = np.sign(angle[100:200]) * (angle_limit + boundary[100:200, 1])
    position[100:200] *= 0.5  # within 20 px: the angle decides
    states[200:250, 4] = rng.uniform(0, 0.3, 50)  # goal angles just below 2 pi
    angle[200:250] = -rng.uniform(0.2, 0.6, 50)
    goals = states + np.column_stack([position, angle])
    goals[:, 4] %= 2 * math.pi  # as both envs read angles back
    return states, goals


def _with_velocity(state: np.ndarray) -> np.ndarray:
    """The reference's 7-entry state (agent velocity 0) of a 5-entry one."""
    return np.r_[state, 0.0, 0.0]


def test_pusht_success_is_eval_state(pusht, reference_pusht):
    """Ours is stable-worldmodel's ``PushT.eval_state`` on every pair."""
    eval_state = reference_pusht.eval_state
    states, goals = _pusht_pairs(np.random.default_rng(0), pusht.DEFAULT_SUCCESS_ANGLE)
    is_success = pusht.PushTGoalEnv.is_success
    ours = [is_success(s, g) for s, g in zip(states, goals, strict=True)]
    theirs = [
        bool(eval_state(None, _with_velocity(g), _with_velocity(s))[0])
        for s, g in zip(states, goals, strict=True)
    ]
    assert ours == theirs
    assert 0.2 < np.mean(ours) < 0.8  # both decisions are well represented


def test_pusht_block_only_is_eval_state_with_the_agent_on_its_goal(pusht, reference_pusht):
    """``success_block_only`` (lenient) is ``eval_state`` once the agent sits at the goal's
    agent position: it measures the block alone, and accepts every pair the reference does."""
    eval_state = reference_pusht.eval_state
    states, goals = _pusht_pairs(np.random.default_rng(1), pusht.DEFAULT_SUCCESS_ANGLE)
    is_success = pusht.PushTGoalEnv.is_success
    for s, g in zip(states, goals, strict=True):
        agent_on_goal = np.r_[g[:2], s[2:]]
        lenient = is_success(s, g, block_only=True)
        assert lenient == bool(
            eval_state(None, _with_velocity(g), _with_velocity(agent_on_goal))[0]
        )
        assert lenient or not is_success(s, g)


def _settled(reference, state: np.ndarray) -> bool:
    """Sets ``state`` the way the reference's evaluation does (``_set_state`` runs one
    physics step); True unless that step moved it (agent and block overlapping)."""
    reference._set_state(_with_velocity(state))
    return bool(np.allclose(reference._get_obs()[:5], state, atol=1e-9))


def test_pusht_same_states_and_steps_give_the_same_success(pusht, reference_pusht):
    """From the same 7-value start (the reference's layout: agent velocity appended), with the
    goal the reference reaches after 8 steps, the same actions give equal states and equal
    success decisions at every step (``max_delta=100`` is the reference's action scale; the PD
    targets stay inside our wall clip)."""
    reference = reference_pusht(with_target=False)
    reference.reset(seed=0)
    ours = pusht.PushTGoalEnv(image_size=8, max_delta=100.0)
    rng = np.random.default_rng(2)
    decisions = []
    for start in _pusht_states(rng, 12):
        start[:2] = rng.uniform(150, 350, 2)
        if not _settled(reference, start):
            continue
        start = np.r_[start, rng.uniform(-50, 50, 2)]
        actions = rng.uniform(-0.15, 0.15, (16, 2))
        reference._set_state(start)
        for action in actions[:8]:
            reference.step(action)
        goal = reference._get_obs()
        reference._set_state(start)
        reference._set_goal_state(goal)
        ours.reset(options={"state": start, "goal_state": goal})
        np.testing.assert_allclose(ours.get_state(), reference._get_obs()[:5], atol=1e-9)
        for action in actions:
            assert np.all(np.abs(ours.get_state()[:2] + 100 * action - 256) < 234)  # no clip
            *_, terminated, _, _ = reference.step(action)
            *_, info = ours.step(action)
            np.testing.assert_allclose(info["state"], reference._get_obs()[:5], atol=1e-9)
            assert info["success"] == bool(terminated)
            decisions.append(info["success"])
    assert len(decisions) >= 8 * 16 and 0 < np.mean(decisions) < 1


# Chipmunk draws shapes in the order of its spatial index, which depends on the simulation's
# history; where two shapes touch (the 2 px outline of the block on the agent or a wall) the
# one drawn last differs between our never-stepped canvas and the reference's stepped space.
# Over 177 states at 224 px 89% of the frames were equal and the worst had 0.03% of its
# pixels different.
DRAW_ORDER_PIXELS = 1e-3  # the largest fraction of a frame's pixels allowed to differ


def _differing_pixels(ours: np.ndarray, theirs: np.ndarray) -> float:
    return float(np.any(ours != theirs, axis=-1).mean())


@pytest.mark.parametrize("size", [224, 64])
def test_pusht_reference_frames_equal_the_reference(pusht, reference_pusht, size):
    """``reference_frames=True``: the reference's frames (its default goal zone included),
    equal up to the draw order of touching shapes."""
    reference = reference_pusht(resolution=size)
    reference.reset(seed=0)
    ours = pusht.PushTGoalEnv(image_size=size, reference_frames=True)
    differing = []
    for state in _pusht_states(np.random.default_rng(3), 12):
        if _settled(reference, state):
            differing.append(_differing_pixels(ours.render_state(state), reference.render()))
    assert len(differing) >= 8 and max(differing) <= DRAW_ORDER_PIXELS
    assert np.mean(np.equal(differing, 0)) >= 0.5


def test_pusht_default_frames_differ_by_the_resize(pusht, reference_pusht):
    """Our default frames: the reference's without its goal zone at the 512 px both draw (up
    to the draw order), and at 224 px within a mean of 3 / 255 (box filter against bilinear,
    white drawn as 253)."""
    states = _pusht_states(np.random.default_rng(4), 8)
    for size in (512, 224):
        reference = reference_pusht(resolution=size, with_target=False)
        reference.reset(seed=0)
        ours = pusht.PushTGoalEnv(image_size=size)
        for state in states:
            if not _settled(reference, state):
                continue
            frame, theirs = ours.render_state(state), reference.render()
            if size == 512:
                assert _differing_pixels(frame, theirs) <= DRAW_ORDER_PIXELS
            else:
                assert np.abs(frame.astype(int) - theirs).mean() <= 3.0


# ---------------------------------------------------------------------------- TwoRoom


def _tworoom_free_positions(rng: np.random.Generator, n: int) -> np.ndarray:
    """Reference pixel positions ``[x, y]`` (y down) where a zero step leaves its agent in
    place (inside its border clamp, left or right of its wall with the agent radius) and
    that are free space in ours too."""
    x = np.where(rng.uniform(size=n) < 0.5, rng.uniform(21, 99, n), rng.uniform(125, 203, n))
    return np.column_stack([x, rng.uniform(21, 203, n)])


def _to_ours(position: np.ndarray) -> np.ndarray:
    """A reference pixel position as ours: the same place in the frame, unit square, y up."""
    return np.array([position[0], REFERENCE_FRAME_PX - position[1]]) / REFERENCE_FRAME_PX


def test_tworoom_success_is_the_reference_16_px():
    """The same frame positions give our success and the reference step's ``terminated``
    (distance < 16 px of 224); the old 0.08 radius accepts a superset."""
    module = _reference("envs.two_room.env")
    reference = module.TwoRoomEnv()
    reference.reset(seed=0)
    ours = TwoRoomEnv(image_size=16)
    rng = np.random.default_rng(5)
    n = 200
    states = _tworoom_free_positions(rng, n)
    distance = rng.uniform(0, 32, n)
    distance[:80] = 16 + rng.choice([-1e-3, 1e-3], 80)
    goals = states + _directions(rng, n, 2) * distance[:, None]
    keep = np.all((goals >= 21) & (goals <= 203), axis=1) & (
        (goals[:, 0] < 99) | (goals[:, 0] > 125)
    )
    decisions = []
    for state, goal in zip(states[keep], goals[keep], strict=True):
        reference._set_state(state)
        reference._set_goal_state(goal)
        *_, terminated, _, info = reference.step(np.zeros(2, np.float32))
        np.testing.assert_allclose(info["state"], state, atol=1e-4)  # the zero step kept it
        _, ours_info = ours.reset(options={"state": _to_ours(state), "goal_state": _to_ours(goal)})
        assert ours_info["success"] == bool(terminated)
        lenient = TwoRoomEnv.is_success(_to_ours(state), _to_ours(goal), LENIENT_SUCCESS_RADIUS)
        assert lenient or not ours_info["success"]
        decisions.append(ours_info["success"])
    assert len(decisions) > n // 2 and 0.2 < np.mean(decisions) < 0.8


# ---------------------------------------------------------------------------- Reacher


@pytest.fixture(scope="module")
def reacher() -> type:
    """Our ``ReacherGoalEnv`` class (skips without dm_control)."""
    pytest.importorskip("dm_control")
    return importlib.import_module("tcwm_rl.envs.reacher").ReacherGoalEnv


@pytest.fixture(scope="module")
def reference_reacher(reacher) -> Iterator:
    """The reference's Reacher as its evaluation builds it (``task: qpos_match``)."""
    module = _reference("envs.dmcontrol.reacher")
    env = module.ReacherDMControlWrapper(task="qpos_match", seed=0)
    env.reset(seed=0)
    yield env
    env.close()


def _reacher_pairs(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """(states, goals) at rest: joint errors up to 0.1 rad, on both sides of 0.05 rad, and a
    shoulder wound a full turn."""
    n = 200
    goals = np.column_stack(
        [rng.uniform(-math.pi, math.pi, n), rng.uniform(-2.7, 2.7, n), np.zeros((n, 2))]
    )
    error = rng.uniform(-0.1, 0.1, (n, 2))
    joint = rng.integers(0, 2, 80)
    error[np.arange(80), joint] = rng.choice([-1, 1], 80) * (0.05 + rng.choice([-1e-7, 1e-7], 80))
    error[np.arange(80), 1 - joint] = rng.uniform(-0.04, 0.04, 80)
    error[80:100] = rng.uniform(-0.04, 0.04, (20, 2))
    error[80:100, 0] += 2 * math.pi
    return goals + np.column_stack([error, np.zeros((n, 2))]), goals


def _reference_qpos_match(reference, state: np.ndarray, goal: np.ndarray) -> bool:
    reference.set_state(state[:2], state[2:])
    reference.set_target_qpos(goal[:2])
    return reference.env.task.get_termination(reference.env.physics) is not None


def test_reacher_success_is_qpos_match(reacher, reference_reacher):
    """Ours is ``ReacherQPosMatchTask.get_termination`` on every pair (raw angles: a full
    turn of the shoulder is no success in either)."""
    ours = reacher(image_size=8)
    states, goals = _reacher_pairs(np.random.default_rng(6))
    decisions = []
    for state, goal in zip(states, goals, strict=True):
        success = ours.is_success(state, goal)
        assert success == _reference_qpos_match(reference_reacher, state, goal)
        decisions.append(success)
    assert 0.2 < np.mean(decisions) < 0.8
    _, info = ours.reset(options={"state": states[0], "goal_state": goals[0]})
    assert info["success"] == decisions[0]
    ours.close()


def test_reacher_fingertip_option_uses_the_reference_fingertip(reacher, reference_reacher):
    """``success_fingertip`` (lenient): the reference env's own ``finger_pos`` within 5 cm."""
    ours = reacher(image_size=8, success_fingertip=True)
    rng = np.random.default_rng(7)
    states, goals = _reacher_pairs(rng)
    states[:, :2] = goals[:, :2] + rng.uniform(-0.4, 0.4, (len(goals), 2))
    decisions = []
    for state, goal in zip(states, goals, strict=True):
        fingertips = []
        for pose in (state, goal):
            reference_reacher.set_state(pose[:2], pose[2:])
            fingertips.append(reference_reacher.info["finger_pos"])
        expected = np.linalg.norm(fingertips[0] - fingertips[1]) < 0.05
        assert ours.is_success(state, goal) == expected
        decisions.append(expected)
    assert 0.2 < np.mean(decisions) < 0.8
    ours.close()


def test_reacher_action_repeat_2_steps_as_the_reference(reacher, reference_reacher):
    """``action_repeat=2``: the reference's steps (two physics steps per action, stopping at
    the first that matches the goal) give equal states and the same first success."""
    ours = reacher(image_size=8, action_repeat=2)
    rng = np.random.default_rng(8)
    success_steps = []
    for _ in range(4):
        start = np.r_[rng.uniform(-math.pi, math.pi), rng.uniform(-2.5, 2.5), 0.0, 0.0]
        actions = rng.uniform(-1, 1, (12, 2))
        reference_reacher.reset(seed=0)
        reference_reacher.env.task.target_qpos = None  # no goal: record where the arm goes
        reference_reacher.set_state(start[:2], start[2:])
        for action in actions[:6]:
            reference_reacher.step(action)
        goal = np.r_[reference_reacher.env.physics.data.qpos, 0.0, 0.0]
        reference_reacher.reset(seed=0)
        reference_reacher.set_state(start[:2], start[2:])
        reference_reacher.set_target_qpos(goal[:2])
        ours.reset(options={"state": start, "goal_state": goal})
        for step, action in enumerate(actions, 1):
            _, _, terminated, _, info = reference_reacher.step(action)
            *_, ours_info = ours.step(action)
            np.testing.assert_allclose(
                ours_info["state"], np.r_[info["qpos"], info["qvel"]], rtol=0, atol=1e-10
            )
            assert ours_info["success"] == terminated
            if terminated:
                success_steps.append(step)
                break
    assert success_steps and max(success_steps) <= 6
    ours.close()


def _reacher_poses(rng: np.random.Generator, n: int) -> np.ndarray:
    return np.column_stack(
        [rng.uniform(-math.pi, math.pi, n), rng.uniform(-2.7, 2.7, n), np.zeros((n, 2))]
    )


@pytest.mark.parametrize("size", [224, 64])
def test_reacher_reference_frames_equal_the_reference(reacher, reference_reacher, size):
    """``reference_frames=True`` (MuJoCo's full shadow map): the reference's frames."""
    ours = reacher(image_size=size, reference_frames=True)
    for state in _reacher_poses(np.random.default_rng(9), 3):
        reference_reacher.set_state(state[:2], state[2:])
        np.testing.assert_array_equal(
            ours.render_state(state), reference_reacher.render(size, size)
        )
    ours.close()


def test_reacher_default_frames_within_the_shadow_tolerance(reacher, reference_reacher):
    """The default small shadow map moves a few shadow-edge pixels: at 224 px a mean below
    0.5 / 255, under 5% of the pixels different."""
    ours = reacher(image_size=224)
    for state in _reacher_poses(np.random.default_rng(10), 3):
        reference_reacher.set_state(state[:2], state[2:])
        difference = np.abs(
            ours.render_state(state).astype(int) - reference_reacher.render(224, 224)
        )
        assert difference.mean() < 0.5 and (difference > 0).mean() < 0.05
    ours.close()


# ---------------------------------------------------------------------------- Cube

CUBE_SIZE = 64


@pytest.fixture(scope="module")
def cube_envs() -> Iterator[tuple]:
    """(the reference's cube env as its evaluation builds it, ours with ``reference_frames``);
    skips without OGBench."""
    pytest.importorskip("ogbench")
    cube = importlib.import_module("tcwm_rl.envs.cube")
    module = _reference("envs.ogbench.cube_env")
    reference = module.CubeEnv(
        env_type="single",
        ob_type="states",
        multiview=False,
        width=CUBE_SIZE,
        height=CUBE_SIZE,
        visualize_info=False,
        terminate_at_goal=True,
    )
    reference.reset(seed=0)
    ours = cube.CubeGoalEnv(image_size=CUBE_SIZE, reference_frames=True)
    yield reference, ours
    ours.close()
    reference.close()


def test_cube_success_is_the_reference_per_cube_threshold(cube_envs):
    """Ours is the reference's ``_compute_successes`` (cube within 0.04 m of its target,
    inclusive) with the target set to the goal's cube position, as its evaluation sets it."""
    reference, ours = cube_envs
    rng = np.random.default_rng(11)
    nq = reference._model.nq
    cube_qpos = int(reference._model.joint("object_joint_0").qposadr[0])  # the same layout
    cube_xyz = slice(cube_qpos, cube_qpos + 3)
    ours.reset(seed=0)
    state = ours.get_state()
    cube = ours.cube_position(state)
    n = 200
    distance = rng.uniform(0, 0.08, n)
    distance[:60] = 0.04 + rng.choice([-1e-9, 0.0, 1e-9], 60)
    decisions = []
    for offset in _directions(rng, n, 3) * distance[:, None]:
        goal = state.copy()
        goal[cube_xyz] = cube + offset
        reference.set_state(state[:nq], state[nq:])
        reference.set_target_pos(0, goal[cube_xyz])
        success = ours.is_success(state, goal)
        assert success == reference._compute_successes()[0]
        decisions.append(success)
    assert 0.2 < np.mean(decisions) < 0.8


def test_cube_reference_frames_equal_the_reference(cube_envs):
    """``reference_frames=True`` (opaque arm, full shadow map): the reference's frames."""
    reference, ours = cube_envs
    nq = reference._model.nq
    ours.reset(seed=0)
    for state in (ours.get_state(), ours.goal_state):  # two scenes drawn as OGBench draws them
        reference.set_state(state[:nq], state[nq:])
        np.testing.assert_array_equal(ours.render_state(state), reference.render())
