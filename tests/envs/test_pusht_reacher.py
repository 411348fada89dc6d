"""Tests for the PushT and Reacher goal envs (tcwm_rl.envs.pusht / tcwm_rl.envs.reacher); the
contract every goal env keeps is in test_goal_env_contract.py."""

import math

import numpy as np
import pygame
import pytest
from gym_pusht.envs import PushTEnv

from tcwm_rl.data import POLICIES, CorrelatedRandomPolicy
from tcwm_rl.envs import GOAL_ENVS, make_goal_gym_env
from tcwm_rl.envs.pusht import (
    PushTGoalEnv,
    PushTScriptedPolicy,
    block_center,
    reset_to_state_arg,
)
from tcwm_rl.envs.reacher import ReacherGoalEnv, reacher_proprio

SIZE = 32


@pytest.fixture(scope="module")
def pusht() -> PushTGoalEnv:
    return PushTGoalEnv(image_size=SIZE)


@pytest.fixture(scope="module")
def reacher() -> ReacherGoalEnv:
    env = ReacherGoalEnv(image_size=SIZE)
    yield env
    env.close()


def _advance(env, steps: int, seed: int = 0) -> np.ndarray:
    """Random actions for ``steps`` steps from a seeded reset; returns the state reached."""
    rng = np.random.default_rng(seed)
    env.reset(seed=seed)
    for _ in range(steps):
        env.step(rng.uniform(-1, 1, 2).astype(np.float32))
    return env.get_state()


def test_registered():
    assert {"pusht", "reacher"} <= set(GOAL_ENVS)
    assert list(POLICIES["pusht"]) == ["scripted", "random"]
    assert list(POLICIES["reacher"]) == ["correlated", "random"]
    assert isinstance(make_goal_gym_env("pusht", image_size=SIZE), PushTGoalEnv)


# ---------------------------------------------------------------------------- PushT


def test_pusht_reset_to_state_reference_points(pusht):
    """gym-pusht's reset_to_state reads (300, 300) at angle 0.5 back as (321.6, 305.5);
    ours reads back what was given."""
    state = np.array([100.0, 100.0, 300.0, 300.0, 0.5])
    pusht.reset(options={"state": state})
    np.testing.assert_allclose(pusht.get_state(), state, atol=1e-9)
    np.testing.assert_allclose(
        reset_to_state_arg(state)[2:4] - state[2:4],
        block_center(state) - block_center(np.r_[state[:4], 0.0]),
    )
    np.testing.assert_allclose(block_center(np.r_[state[:4], 0.0]), [300.0, 345.0])


def test_pusht_angle_wrapped_and_round_trips(pusht):
    pusht.reset(options={"state": [100.0, 100.0, 250.0, 250.0, -0.5]})
    state = pusht.get_state()
    assert state[4] == pytest.approx(2 * math.pi - 0.5)
    pusht.reset(options={"state": state})
    np.testing.assert_allclose(pusht.get_state(), state, atol=1e-9)


def test_pusht_reference_layout_state_sets_the_agent_velocity(pusht):
    """stable-worldmodel's 7-value state: its agent moves one physics step (0.01 s) at the
    appended velocity and keeps it; a goal's velocity is dropped."""
    state = np.array([100.0, 100.0, 300.0, 300.0, 0.5, 40.0, -20.0])
    pusht.reset(options={"state": state, "goal_state": state})
    moved = pusht.get_state()
    np.testing.assert_allclose(moved, state[:5] + [0.4, -0.2, 0, 0, 0], atol=1e-9)
    pusht.step(
        np.zeros(2, np.float32)
    )  # the PD target is where the agent is: only its velocity moves it
    drift = pusht.get_state() - moved
    assert drift[0] > 0.5 and drift[1] < -0.25 and np.all(drift[2:] == 0)
    pusht.reset(options={"state": moved})  # the same place at rest stays put
    pusht.step(np.zeros(2, np.float32))
    np.testing.assert_allclose(pusht.get_state(), moved, atol=1e-9)
    assert pusht.goal_state.shape == (5,)
    with pytest.raises(ValueError, match="7 values"):
        pusht.reset(options={"state": state[:6]})


def test_pusht_render_is_gym_pusht_frame_without_goal_zone():
    env = PushTGoalEnv(image_size=512)
    reference = PushTEnv(
        obs_type="state", render_mode="rgb_array", visualization_width=512, visualization_height=512
    )
    reference.reset(options={"reset_to_state": reset_to_state_arg(_advance(env, 5))})
    theirs, mine = reference.render(), env.render()
    goal_zone = np.all(theirs == pygame.Color("LightGreen")[:3], axis=-1)
    assert goal_zone.any()
    np.testing.assert_array_equal(mine[~goal_zone], theirs[~goal_zone])
    assert not np.all(mine == pygame.Color("LightGreen")[:3], axis=-1).any()


def test_pusht_actions_are_relative_moves(pusht):
    start = np.array([200.0, 200.0, 400.0, 400.0, 0.0])
    pusht.reset(options={"state": start})
    pusht.step(np.zeros(2, np.float32))
    np.testing.assert_allclose(pusht.get_state()[:2], start[:2], atol=1e-9)
    for _ in range(5):
        pusht.step(np.array([1.0, 0.0], np.float32))
    moved = pusht.get_state()[:2] - start[:2]
    assert 0 < moved[0] <= 5 * pusht.max_delta and abs(moved[1]) < 1e-6


@pytest.mark.parametrize(
    ("offset", "angle", "success"),
    [
        (19.0, 0.0, True),
        (21.0, 0.0, False),
        (0.0, math.pi / 9 - 0.01, True),
        (0.0, math.pi / 9 + 0.01, False),
        (0.0, -(math.pi / 9 - 0.01), True),
        (0.0, 2 * math.pi - (math.pi / 9 - 0.01), True),  # wrapped to -(pi/9 - 0.01)
        (19.0, math.pi / 9 - 0.01, True),
    ],
)
def test_pusht_success_boundaries(pusht, offset, angle, success):
    goal = np.array([400.0, 100.0, 250.0, 250.0, 6.2])
    direction = np.array([0.6, 0.8])
    state = np.r_[goal[:2], goal[2:4] + offset * direction, goal[4] + angle]  # agent at its goal
    assert PushTGoalEnv.is_success(state, goal) is success
    _, info = pusht.reset(options={"state": state, "goal_state": goal})
    assert info["success"] is success


def test_pusht_success_counts_the_agent_as_the_reference():
    """stable-worldmodel's eval_state: the norm over [agent_x, agent_y, block_x, block_y]
    below 20 px; ``success_block_only`` (lenient) measures the block alone."""
    goal = np.array([400.0, 100.0, 250.0, 250.0, 0.0])
    state = goal + np.array([12.0, 0.0, 0.0, 12.0, 0.0])  # joint distance 12 * sqrt(2) ~ 17
    assert PushTGoalEnv.is_success(state, goal)
    far = goal + np.array([15.0, 0.0, 0.0, 15.0, 0.0])  # ~21.2 px jointly, 15 px for the block
    assert not PushTGoalEnv.is_success(far, goal)
    assert PushTGoalEnv.is_success(far, goal, block_only=True)
    away = goal + np.array([300.0, 300.0, 0.0, 0.0, 0.0])  # the block on its goal, agent away
    assert not PushTGoalEnv.is_success(away, goal)
    env = PushTGoalEnv(image_size=8)
    assert env.reset(options={"state": far, "goal_state": goal})[1]["success"] is False
    lenient = PushTGoalEnv(image_size=8, success_block_only=True)
    assert lenient.reset(options={"state": far, "goal_state": goal})[1]["success"] is True


def test_pusht_scripted_policy_moves_the_block_more_than_random(pusht):
    rng = np.random.default_rng(0)
    moves = {"scripted": [], "random": []}
    for name, factory in POLICIES["pusht"].items():
        for seed in range(4):
            pusht.reset(seed=seed)
            policy = factory()
            start = block_center(pusht.get_state())
            for _ in range(100):
                pusht.step(policy(pusht, rng))
            moves[name].append(np.linalg.norm(block_center(pusht.get_state()) - start))
    assert POLICIES["pusht"]["scripted"] is PushTScriptedPolicy
    assert np.mean(moves["scripted"]) > 60.0
    assert np.mean(moves["scripted"]) > 3 * np.mean(moves["random"])


def test_reacher_correlated_policy_sweeps_farther_than_random(reacher):
    rng = np.random.default_rng(0)
    sweep = {"correlated": [], "random": []}
    actions = []
    for name, factory in POLICIES["reacher"].items():
        for seed in range(2):
            reacher.reset(seed=seed)
            policy = factory()
            start = reacher.fingertip(reacher.get_state())
            for _ in range(25):  # the protocol's goal offset
                action = policy(reacher, rng)
                assert reacher.action_space.contains(action)
                if name == "correlated":
                    actions.append(action)
                reacher.step(action)
            sweep[name].append(np.linalg.norm(reacher.fingertip(reacher.get_state()) - start))
    assert POLICIES["reacher"]["correlated"] is CorrelatedRandomPolicy
    lagged = np.stack(actions)
    assert np.corrcoef(lagged[:-1, 0], lagged[1:, 0])[0, 1] > 0.7  # actions persist
    assert np.mean(sweep["correlated"]) > 2 * np.mean(sweep["random"])
    with pytest.raises(ValueError, match="rho"):
        CorrelatedRandomPolicy(rho=1.0)


def test_pusht_bad_thresholds_raise():
    for field in ("max_delta", "success_distance", "success_angle"):
        with pytest.raises(ValueError, match=field):
            PushTGoalEnv(**{field: 0.0})


# ---------------------------------------------------------------------------- Reacher


def _rotated_by_fingertip_distance(env: ReacherGoalEnv, goal: np.ndarray, distance: float):
    """``goal`` with the shoulder turned so that the fingertip moves ``distance`` away."""
    radius = float(np.linalg.norm(env.fingertip(goal)))
    turn = 2 * math.asin(distance / (2 * radius))
    return goal + np.array([turn, 0.0, 0.0, 0.0])


@pytest.mark.parametrize(("error", "success"), [(0.0499, True), (0.0501, False)])
def test_reacher_success_boundary_is_per_joint(reacher, error, success):
    """Stable-worldmodel's criterion: every joint strictly within 0.05 rad of the goal's."""
    goal = np.array([0.3, 1.0, 0.0, 0.0])
    for joint in (0, 1):
        state = goal.copy()
        state[joint] -= error
        state[1 - joint] += 0.049
        assert reacher.is_success(state, goal) is success
        _, info = reacher.reset(options={"state": state, "goal_state": goal})
        assert info["success"] is success


@pytest.mark.parametrize(("distance", "success"), [(0.049, True), (0.051, False)])
def test_reacher_fingertip_success_boundary(reacher, distance, success):
    """``success_fingertip`` (lenient): the fingertip strictly within 5 cm of the goal's, however
    far the joints are (a 5 cm shoulder turn is ~0.22 rad)."""
    env = ReacherGoalEnv(image_size=SIZE, success_fingertip=True)
    goal = np.array([0.3, 1.0, 0.0, 0.0])
    state = _rotated_by_fingertip_distance(env, goal, distance)
    gap = np.linalg.norm(env.fingertip(state) - env.fingertip(goal))
    assert gap == pytest.approx(distance)
    assert env.is_success(state, goal) is success
    _, info = env.reset(options={"state": state, "goal_state": goal})
    assert info["success"] is success
    assert not reacher.is_success(state, goal)  # the default criterion: joints 0.2 rad off
    env.close()


def test_reacher_success_ignores_velocity_and_counts_winding(reacher):
    """Raw joint angles, as the reference: a full shoulder turn is no success (the frame and
    the proprio are the same); the fingertip criterion accepts it."""
    goal = np.array([0.3, 1.0, 0.0, 0.0])
    assert reacher.is_success(goal + np.array([0.0, 0.0, 5.0, -5.0]), goal)
    wound = goal + np.array([2 * math.pi, 0.0, 0.0, 0.0])
    assert not reacher.is_success(wound, goal)
    fingertip = ReacherGoalEnv(image_size=SIZE, success_fingertip=True)
    assert fingertip.is_success(wound, goal)
    fingertip.close()
    np.testing.assert_allclose(reacher_proprio(wound), reacher_proprio(goal), atol=1e-6)


def test_reacher_fingertip_is_the_two_link_chain(reacher):
    q = np.array([0.7, -1.2])
    expected = 0.12 * np.array([np.cos(q[0]), np.sin(q[0])]) + 0.12 * np.array(
        [np.cos(q.sum()), np.sin(q.sum())]
    )
    np.testing.assert_allclose(reacher.fingertip(np.r_[q, 0.0, 0.0]), expected, atol=1e-9)


def test_reacher_proprio_layout(reacher):
    state = _advance(reacher, 10)
    obs, _ = reacher.reset(options={"state": state})
    q, dq = state[:2], state[2:]
    expected = [np.cos(q[0]), np.sin(q[0]), np.cos(q[1]), np.sin(q[1]), dq[0], dq[1]]
    np.testing.assert_allclose(obs["proprio"], expected, atol=1e-6)


def test_reacher_bad_arguments_raise():
    with pytest.raises(ValueError, match="success_radius"):
        ReacherGoalEnv(success_radius=0.0)
    with pytest.raises(ValueError, match="success_tolerance"):
        ReacherGoalEnv(success_tolerance=-0.1)
    with pytest.raises(ValueError, match="action_repeat"):
        ReacherGoalEnv(action_repeat=0)
    with pytest.raises(ValueError, match="camera_id"):
        ReacherGoalEnv(camera_id=99)
