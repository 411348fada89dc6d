"""Tests for the TwoRoom goal env and tcwm_rl.envs.goal (make_goal_env / make_goal_gym_env);
the contract every goal env keeps is in test_goal_env_contract.py."""

import numpy as np
import pytest
import torch
from torchrl.envs.utils import check_env_specs

from tcwm_rl.envs import (
    GOAL_ENVS,
    TwoRoomEnv,
    make_goal_env,
    make_goal_gym_env,
    tworoom_expert,
)
from tcwm_rl.envs.tworoom import LENIENT_SUCCESS_RADIUS

SIZE = 32


@pytest.fixture
def env() -> TwoRoomEnv:
    return TwoRoomEnv(image_size=SIZE)


def _run_expert(env: TwoRoomEnv, noise: float, episodes: int = 20) -> int:
    """Number of cross-room episodes (seeded) the expert finishes within 100 steps."""
    rng = np.random.default_rng(0)
    successes = 0
    for seed in range(episodes):
        env.reset(seed=seed)
        for _ in range(100):
            action = tworoom_expert(env.get_state(), env.goal_state, rng, noise=noise)
            *_, info = env.step(action)
            if info["success"]:
                successes += 1
                break
    return successes


def test_reset_to_given_state_and_goal(env):
    state, goal = np.array([0.2, 0.7]), np.array([0.9, 0.1])
    obs, info = env.reset(options={"state": state, "goal_state": goal})
    np.testing.assert_allclose(env.get_state(), state)
    np.testing.assert_allclose(env.goal_state, goal)
    np.testing.assert_allclose(obs["proprio"], state)
    np.testing.assert_allclose(obs["goal_proprio"], goal)
    _, reward, *_ = env.step(np.zeros(2))
    assert reward == pytest.approx(-np.linalg.norm(state - goal))
    # only one given: the other is drawn in free space
    env.reset(seed=1, options={"state": state})
    np.testing.assert_allclose(env.get_state(), state)
    assert not env.geometry.in_wall(env.goal_state)


def test_random_resets_avoid_wall_and_mix_rooms(env):
    rooms = []
    for seed in range(200):
        env.reset(seed=seed)
        state, goal = env.get_state(), env.goal_state
        assert not env.geometry.in_wall(state) and not env.geometry.in_wall(goal)
        rooms.append(env.geometry.room(state) != env.geometry.room(goal))
    assert 0.35 < np.mean(rooms) < 0.65
    always = TwoRoomEnv(image_size=SIZE, cross_room_prob=1.0)
    for seed in range(20):
        always.reset(seed=seed)
        assert always.geometry.room(always.get_state()) != always.geometry.room(always.goal_state)


def test_reset_seed_is_deterministic(env):
    first, _ = env.reset(seed=3)
    second, _ = env.reset(seed=3)
    np.testing.assert_array_equal(first["proprio"], second["proprio"])
    np.testing.assert_array_equal(first["goal_pixels"], second["goal_pixels"])


def test_wall_blocks_outside_door(env):
    env.reset(options={"state": [0.46, 0.2], "goal_state": [0.9, 0.9]})
    for _ in range(5):
        env.step(np.array([1.0, 0.0]))
    np.testing.assert_allclose(env.get_state(), [env.geometry.wall_lo, 0.2])
    # from the right room too, and a diagonal move keeps its y component
    env.reset(options={"state": [0.54, 0.8]})
    env.step(np.array([-1.0, 0.4]))
    np.testing.assert_allclose(env.get_state(), [env.geometry.wall_hi, 0.82])


def test_door_lets_agent_pass(env):
    env.reset(options={"state": [0.4, 0.5], "goal_state": [0.9, 0.5]})
    for _ in range(5):
        env.step(np.array([1.0, 0.0]))
    np.testing.assert_allclose(env.get_state(), [0.65, 0.5])
    # inside the door, the door frame stops vertical moves
    env.reset(options={"state": [0.5, 0.58]})
    env.step(np.array([0.0, 1.0]))
    np.testing.assert_allclose(env.get_state(), [0.5, env.geometry.door_hi])


def test_arena_clips_moves(env):
    env.reset(options={"state": [0.02, 0.98]})
    env.step(np.array([-1.0, 1.0]))
    np.testing.assert_allclose(env.get_state(), [0.0, 1.0])


def test_success_at_radius_boundary():
    # 0.25, 0.375 and 0.125 are exact in binary: the distance is exactly the radius
    env = TwoRoomEnv(image_size=SIZE, success_radius=0.125)
    _, info = env.reset(options={"state": [0.25, 0.5], "goal_state": [0.375, 0.5]})
    assert info["success"] is False  # strict: distance < radius
    assert not TwoRoomEnv.is_success([0.25, 0.5], [0.375, 0.5], radius=0.125)
    assert TwoRoomEnv.is_success([0.25, 0.5], [0.37, 0.5], radius=0.125)
    # default radius: stable-worldmodel's 16 px of its 224 px frame (0.0714); 0.08 was lenient
    assert TwoRoomEnv.is_success([0.2, 0.2], [0.2, 0.271])
    assert not TwoRoomEnv.is_success([0.2, 0.2], [0.2, 0.273])
    assert TwoRoomEnv.is_success([0.2, 0.2], [0.2, 0.273], radius=LENIENT_SUCCESS_RADIUS)
    _, info = env.reset(options={"state": [0.25, 0.5], "goal_state": [0.3, 0.5]})
    assert info["success"] is True


def test_truncation_after_max_episode_steps():
    env = TwoRoomEnv(image_size=SIZE, max_episode_steps=3)
    env.reset(seed=0)
    truncations = [env.step(np.zeros(2))[3] for _ in range(3)]
    assert truncations == [False, False, True]


def test_expert_reaches_goal_in_other_room():
    env = TwoRoomEnv(image_size=SIZE, cross_room_prob=1.0)
    assert _run_expert(env, noise=0.0) >= 19
    assert _run_expert(env, noise=0.3) >= 15


def test_expert_action_is_bounded():
    rng = np.random.default_rng(0)
    action = tworoom_expert(np.array([0.1, 0.1]), np.array([0.9, 0.9]), rng, noise=5.0)
    assert action.dtype == np.float32 and action.shape == (2,)
    assert np.all(np.abs(action) <= 1)


def test_render_state_and_goal_image(env):
    obs, _ = env.reset(options={"state": [0.2, 0.3], "goal_state": [0.8, 0.7]})
    np.testing.assert_array_equal(obs["goal_pixels"], env.render_state(env.goal_state))
    np.testing.assert_array_equal(obs["pixels"], env.render_state(env.get_state()))
    np.testing.assert_array_equal(env.render(), obs["pixels"])
    assert not np.array_equal(env.render_state([0.2, 0.3]), env.render_state([0.3, 0.3]))
    assert not np.array_equal(obs["pixels"], obs["goal_pixels"])


def test_background_shows_wall_and_door(env):
    image = env.render_state([0.1, 0.1])
    wall_col = int(env.geometry.wall_x * SIZE)
    top, door, bottom = image[2, wall_col], image[SIZE // 2, wall_col], image[-3, wall_col]
    assert top.mean() < 100 and bottom.mean() < 100  # dark wall
    assert door.mean() > 200  # light gap
    # the smallest size still draws a wall column
    small = TwoRoomEnv(image_size=8).render_state([0.1, 0.1])
    assert small[0].min() < 100


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"image_size": 4}, "image_size"),
        ({"max_speed": 0.0}, "max_speed"),
        ({"max_speed": -0.1}, "max_speed"),
        ({"success_radius": 0.0}, "success_radius"),
        ({"door_height": 1.5}, "door_height"),
        ({"door_y": 0.95}, "door_y"),
        ({"wall_thickness": 0.0}, "wall_thickness"),
        ({"cross_room_prob": 2.0}, "cross_room_prob"),
        ({"max_episode_steps": 0}, "max_episode_steps"),
        ({"render_mode": "human"}, "render_mode"),
    ],
)
def test_bad_constructor_arguments(kwargs, match):
    with pytest.raises(ValueError, match=match):
        TwoRoomEnv(**kwargs)


@pytest.mark.parametrize(
    ("options", "match"),
    [
        ({"state": [0.5, 0.2]}, r"'state'.*inside the wall"),
        ({"goal_state": [0.5, 0.9]}, r"'goal_state'.*inside the wall"),
        ({"state": [1.2, 0.5]}, r"'state'.*\[0, 1\]"),
        ({"goal_state": [0.1, 0.2, 0.3]}, r"'goal_state'.*\[x, y\]"),
    ],
)
def test_bad_reset_state(env, options, match):
    with pytest.raises(ValueError, match=match):
        env.reset(options=options)


def test_door_state_is_valid(env):
    env.reset(options={"state": [0.5, 0.5]})
    np.testing.assert_allclose(env.get_state(), [0.5, 0.5])


def test_unknown_goal_env_name():
    assert "tworoom" in GOAL_ENVS
    with pytest.raises(ValueError, match=r"'nope'.*tworoom"):
        make_goal_gym_env("nope")
    with pytest.raises(ValueError, match="nope"):
        make_goal_env("nope")


def test_make_goal_gym_env_passes_arguments():
    env = make_goal_gym_env("tworoom", image_size=16, seed=0, max_speed=0.1)
    assert isinstance(env, TwoRoomEnv)
    assert env.image_size == 16 and env.max_speed == 0.1
    env.get_state()  # seeded: already reset


@pytest.fixture(scope="module")
def torchrl_env():
    return make_goal_env("tworoom", image_size=SIZE, seed=0)


def test_torchrl_env_specs(torchrl_env):
    check_env_specs(torchrl_env)
    assert torchrl_env.max_episode_steps == 100
    assert torchrl_env.action_repeat == 1
    assert torchrl_env.env_name == "tworoom"
    spec = torchrl_env.action_spec
    assert spec.dtype == torch.float32 and spec.shape == (2,)
    assert torch.equal(spec.space.low, -torch.ones(2))
    assert torch.equal(spec.space.high, torch.ones(2))


def test_torchrl_rollout_keys(torchrl_env):
    T = 20
    td = torchrl_env.rollout(T)
    assert td.shape == (T,)
    for root in (td, td["next"]):
        for key in ("pixels", "goal_pixels"):
            assert root[key].dtype == torch.uint8 and root[key].shape == (T, 3, SIZE, SIZE)
        for key in ("proprio", "goal_proprio"):
            assert root[key].dtype == torch.float32 and root[key].shape == (T, 2)
        assert root["success"].dtype == torch.bool and root["success"].shape == (T, 1)
    assert td["action"].dtype == torch.float32 and td["action"].shape == (T, 2)
    assert td["next", "reward"].dtype == torch.float32 and td["next", "reward"].shape == (T, 1)
    for key in ("done", "terminated", "truncated"):
        assert td["next", key].dtype == torch.bool and td["next", key].shape == (T, 1)
    assert td["is_init"][0].item() and not td["is_init"][1:].any()
    # the goal is fixed within an episode; channel-first pixels match the gym frame
    assert (td["goal_proprio"] == td["goal_proprio"][0]).all()
    last = td["next", "proprio"][-1].double().numpy()
    frame = torch.from_numpy(TwoRoomEnv(image_size=SIZE).render_state(last))
    assert torch.equal(td["next", "pixels"][-1], frame.permute(2, 0, 1))


def test_torchrl_success_and_reward(torchrl_env):
    # reset options reach the gymnasium env
    td = torchrl_env.reset(options={"state": [0.2, 0.5], "goal_state": [0.22, 0.5]})
    assert torch.equal(td["proprio"], torch.tensor([0.2, 0.5]))
    assert td["success"].item()
    td = torchrl_env.step(td.set("action", torch.zeros(2)))
    assert td["next", "success"].item()
    assert td["next", "reward"].item() == pytest.approx(-0.02)


def test_torchrl_seed_is_deterministic():
    first = make_goal_env("tworoom", image_size=SIZE, seed=5).reset()
    second = make_goal_env("tworoom", image_size=SIZE, seed=5).reset()
    assert torch.equal(first["proprio"], second["proprio"])
    assert torch.equal(first["goal_proprio"], second["goal_proprio"])
