"""Tests for the cube goal env (tcwm_rl.envs.cube, over OGBench's visual-cube-single-v0); the
contract every goal env keeps is in test_goal_env_contract.py.

Frames cost ~0.2 s each on CPU, so the tests take few steps at a small image size.
"""

import numpy as np
import pytest

from tcwm_rl.data import POLICIES
from tcwm_rl.envs import GOAL_ENVS
from tcwm_rl.envs.cube import CubeGoalEnv, CubeScriptedPusher
from tcwm_rl.envs.goal import GOAL_ENV_CONSTRUCTORS

SIZE = 32
STATE_DIM = 41  # qpos (21) + qvel (20)
CUBE = slice(14, 17)  # the cube's xyz in qpos


@pytest.fixture(scope="module")
def env() -> CubeGoalEnv:
    env = CubeGoalEnv(image_size=SIZE)
    yield env
    env.close()


def _advance(env: CubeGoalEnv, steps: int, seed: int = 0) -> np.ndarray:
    """Random actions for ``steps`` steps from a seeded reset; returns the state reached."""
    rng = np.random.default_rng(seed)
    env.reset(seed=seed)
    for _ in range(steps):
        env.step(rng.uniform(-1, 1, 5).astype(np.float32))
    return env.get_state()


def test_registered():
    assert "cube" in GOAL_ENVS and GOAL_ENV_CONSTRUCTORS["cube"] is CubeGoalEnv
    assert list(POLICIES["cube"]) == ["scripted", "random"]
    assert POLICIES["cube"]["scripted"] is CubeScriptedPusher


def test_observation_keys_dtypes_shapes(env):
    obs, info = env.reset(seed=0)
    assert set(obs) == {"pixels", "proprio", "goal_pixels", "goal_proprio"}
    for key in ("pixels", "goal_pixels"):
        assert obs[key].dtype == np.uint8 and obs[key].shape == (SIZE, SIZE, 3)
    for key in ("proprio", "goal_proprio"):
        assert obs[key].dtype == np.float32 and obs[key].shape == (6,)
    assert env.observation_space.contains(obs)
    assert env.action_space.shape == (5,) and env.action_space.dtype == np.float32
    assert np.all(env.action_space.low == -1) and np.all(env.action_space.high == 1)
    assert isinstance(info["success"], bool)
    assert env.get_state().shape == (STATE_DIM,)
    np.testing.assert_array_equal(info["state"], env.get_state())
    obs, reward, terminated, truncated, info = env.step(np.zeros(5, np.float32))
    assert env.observation_space.contains(obs)
    assert isinstance(reward, float) and reward <= 0
    assert terminated is False and truncated is False
    np.testing.assert_array_equal(env.render(), obs["pixels"])


def test_reset_to_state_reproduces_it(env):
    state = _advance(env, 2)  # the arm is moving: non-zero velocities
    goal = env.goal_state
    assert np.abs(state[21:]).max() > 1e-3
    for given in (state, state.astype(np.float32)):
        obs, info = env.reset(options={"state": given, "goal_state": goal})
        np.testing.assert_allclose(env.get_state(), given, rtol=0, atol=1e-12)
        np.testing.assert_allclose(env.get_state(), state, rtol=0, atol=1e-6)
        np.testing.assert_array_equal(obs["pixels"], env.render_state(given))
        np.testing.assert_array_equal(obs["goal_pixels"], env.render_state(goal))
        np.testing.assert_array_equal(obs["goal_proprio"], env.proprio(goal))
        np.testing.assert_array_equal(env.goal_state, goal)
        np.testing.assert_array_equal(info["state"], env.get_state())
    np.testing.assert_array_equal(env.get_state(), state.astype(np.float32))  # render_state kept it
    # A reset state alone determines the next one; its pixels are those of the state reached.
    action = np.array([0.5, -0.5, 0.3, 0.2, 1.0], np.float32)
    reached = []
    for _ in range(2):
        env.reset(options={"state": state, "goal_state": goal})
        obs, *_ = env.step(action)
        reached.append(env.get_state())
    np.testing.assert_array_equal(reached[0], reached[1])
    np.testing.assert_array_equal(obs["pixels"], env.render_state(reached[1]))


def test_goal_drawn_when_missing(env):
    obs, _ = env.reset(seed=3)
    goal, state = env.goal_state, env.get_state()
    np.testing.assert_array_equal(obs["goal_pixels"], env.render_state(goal))
    assert not np.allclose(goal[CUBE], state[CUBE])
    for drawn in (state, goal):  # on the table in OGBench's sampling area, at rest
        cube = env.cube_position(drawn)
        assert 0.3 <= cube[0] <= 0.55 and -0.3 <= cube[1] <= 0.3 and cube[2] == 0.02
        assert np.all(drawn[21:] == 0)
    env.reset(seed=3)
    np.testing.assert_array_equal(env.get_state(), state)
    np.testing.assert_array_equal(env.goal_state, goal)


@pytest.mark.parametrize(
    ("offset", "success"),
    [
        ((0.0, 0.04, 0.0), True),  # OGBench's rule is inclusive: distance <= 0.04 m
        ((0.0, float(np.nextafter(0.04, 1.0)), 0.0), False),
        ((0.0, -0.039, 0.0), True),
        ((0.0, 0.0, 0.041), False),  # height counts (a lifted cube is not at the goal)
    ],
)
def test_success_boundary(env, offset, success):
    env.reset(seed=0)
    start, goal = env.get_state(), env.goal_state  # different arms; only the cube counts
    goal[CUBE] = [0.4, 0.0, 0.02]
    start[CUBE] = goal[CUBE] + np.array(offset)
    np.testing.assert_array_equal(env.cube_position(start), start[CUBE])
    assert env.is_success(start, goal) is success
    if offset[1] == 0.04:
        assert np.linalg.norm(start[CUBE] - goal[CUBE]) == 0.04
        _, info = env.reset(options={"state": start, "goal_state": goal})
        assert info["success"] is True


@pytest.mark.slow  # 400 rendered steps
def test_scripted_pusher_moves_the_cube_more_than_random(env):
    rng = np.random.default_rng(0)
    moves = {"scripted": [], "random": []}
    for name, factory in POLICIES["cube"].items():
        for seed in range(2):
            env.reset(seed=seed)
            policy = factory()
            start = env.cube_position(env.get_state())
            for _ in range(100):
                env.step(policy(env, rng))
            moves[name].append(np.linalg.norm(env.cube_position(env.get_state()) - start))
    assert np.mean(moves["scripted"]) > 0.05
    assert np.mean(moves["scripted"]) > 3 * np.mean(moves["random"])


def test_a_bad_success_threshold_is_named():
    with pytest.raises(ValueError, match="success_threshold"):
        CubeGoalEnv(success_threshold=0.0)
