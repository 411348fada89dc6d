"""The goal-env contract (tcwm_rl.envs.goal), checked on every env of ``GOAL_ENVS``: keys,
dtypes and shapes, gymnasium's checker, reset to a given state and goal, a goal drawn when
none is given, the TorchRL wrapper, dataset rows that reset back to their state, and errors
that name the bad field. Each env's own physics and success rule are tested in its file."""

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from torchrl.envs.utils import check_env_specs

from tcwm_rl.data import POLICIES, collect_dataset, load_dataset
from tcwm_rl.envs import GOAL_ENVS, make_goal_env, make_goal_gym_env
from tcwm_rl.envs.goal import GOAL_ENV_CONSTRUCTORS

SIZE = 32


@pytest.fixture(scope="module", params=sorted(GOAL_ENVS))
def env(request):
    """One env per name for the module (cube's frames cost ~0.2 s each on CPU)."""
    env = make_goal_gym_env(request.param, image_size=SIZE)
    env.name = request.param
    yield env
    env.close()


def advance(env, steps: int, seed: int = 0) -> np.ndarray:
    """Random actions for ``steps`` steps from a seeded reset; returns the state reached."""
    rng = np.random.default_rng(seed)
    env.reset(seed=seed)
    for _ in range(steps):
        env.step(rng.uniform(-1, 1, env.action_space.shape).astype(np.float32))
    return env.get_state()


def test_every_env_is_registered_with_its_collection_policies(env):
    assert isinstance(env, GOAL_ENV_CONSTRUCTORS[env.name])
    assert "random" in POLICIES[env.name] and len(POLICIES[env.name]) >= 1


def test_observation_keys_dtypes_shapes(env):
    obs, info = env.reset(seed=0)
    assert set(obs) == {"pixels", "proprio", "goal_pixels", "goal_proprio"}
    for key in ("pixels", "goal_pixels"):
        assert obs[key].dtype == np.uint8 and obs[key].shape == (SIZE, SIZE, 3)
    proprio = env.observation_space["proprio"].shape
    for key in ("proprio", "goal_proprio"):
        assert obs[key].dtype == np.float32 and obs[key].shape == proprio
    assert env.observation_space.contains(obs)
    assert env.action_space.dtype == np.float32
    assert np.all(env.action_space.low == -1) and np.all(env.action_space.high == 1)
    assert isinstance(info["success"], bool)
    np.testing.assert_array_equal(info["state"], env.get_state())
    obs, reward, terminated, truncated, info = env.step(
        np.zeros(env.action_space.shape, np.float32)
    )
    assert env.observation_space.contains(obs)
    assert isinstance(reward, float) and reward <= 0
    assert terminated is False and truncated is False
    assert isinstance(info["success"], bool)


@pytest.mark.filterwarnings("ignore::UserWarning")  # no registry spec; unbounded velocities
def test_gymnasium_env_checker(env):
    check_env(env, skip_render_check=True)


def test_reset_to_a_given_state_and_goal_reproduces_them(env):
    state = advance(env, 3)
    goal = advance(env, 2, seed=1)
    for given in (state, state.astype(np.float32)):
        obs, info = env.reset(options={"state": given, "goal_state": goal})
        np.testing.assert_allclose(env.get_state(), given, rtol=0, atol=1e-9)
        np.testing.assert_array_equal(obs["pixels"], env.render_state(given))
        np.testing.assert_array_equal(obs["goal_pixels"], env.render_state(goal))
        np.testing.assert_array_equal(env.goal_state, goal)
        np.testing.assert_array_equal(info["state"], env.get_state())
    # the next step's pixels are those of the state it reaches
    obs, *_ = env.step(np.full(env.action_space.shape, 0.5, np.float32))
    np.testing.assert_array_equal(obs["pixels"], env.render_state(env.get_state()))


def test_a_goal_is_drawn_when_none_is_given(env):
    obs, _ = env.reset(seed=3)
    np.testing.assert_array_equal(obs["goal_pixels"], env.render_state(env.goal_state))
    assert not np.array_equal(env.goal_state, env.get_state())


def test_the_torchrl_wrapper_meets_its_specs(env):
    wrapped = make_goal_env(env.name, image_size=16, seed=0)
    check_env_specs(wrapped)
    td = wrapped.rollout(2)
    assert td["next", "pixels"].shape == (2, 3, 16, 16)
    assert td["action"].shape == (2, *env.action_space.shape)
    assert td["next", "proprio"].shape == (2, *env.observation_space["proprio"].shape)
    assert td["next", "success"].shape == (2, 1)
    wrapped.close()


def test_collected_rows_reset_back_to_their_state(tmp_path, env):
    meta = collect_dataset(
        tmp_path / env.name,
        env.name,
        episodes=1,
        episode_steps=3,
        frame_skip=2,
        image_size=SIZE,
        progress=False,
    )
    assert meta.num_episodes == 1 and meta.policy == next(iter(POLICIES[env.name]))
    rows = load_dataset(tmp_path / env.name).steps
    assert rows["action"].shape == (3, 2 * env.action_space.shape[0])  # blocks of frame_skip
    for index in (0, 2):
        state = rows["state"][index].numpy()
        assert state.dtype == np.float32
        obs, _ = env.reset(options={"state": state, "goal_state": rows["state"][-1].numpy()})
        np.testing.assert_allclose(env.get_state(), state, atol=1e-5)
        np.testing.assert_allclose(obs["proprio"], rows["proprio"][index].numpy(), atol=1e-5)


def test_bad_arguments_name_the_field(env):
    cls = type(env)
    for field, value in (("image_size", 4), ("max_episode_steps", 0)):
        with pytest.raises(ValueError, match=field):
            cls(**{field: value})
    size = env.get_state().shape[0]
    with pytest.raises(ValueError, match="'state'"):
        env.reset(options={"state": np.zeros(size + 1)})
    with pytest.raises(ValueError, match="'goal_state'"):
        env.reset(options={"goal_state": np.full(size, np.nan)})
