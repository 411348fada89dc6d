"""Meta-World v3 envs (``mw/<task>-v3``): TD-MPC2's episodes (``envs/metaworld.py``) by
default, 100 agent steps of 2 env steps, success read at the episode's last step."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import functools

import numpy as np
import pytest
import torch

from tcwm_rl.envs import get_max_episode_steps, make_env
from tcwm_rl.envs import metaworld as metaworld_module
from tcwm_rl.envs.metaworld import make_metaworld_base
from tcwm_rl.loops import evaluate
from tcwm_rl.recipes.tdmpc import tdmpc_discount


def _step(env, td, action):
    td = td.clone(False)
    td["action"] = torch.as_tensor(action, dtype=torch.float32).reshape(env.action_spec.shape)
    return env.step(td)


def _reach(goal_steps: int):
    """A reach-v3 policy: a P-controller to the goal (obs[36:39]) for ``goal_steps`` steps
    of each episode, then back to where the hand started."""
    state = {"t": 0, "start": None}

    def policy(td):
        obs = td["observation"].numpy()
        if td["is_init"].item():
            state["t"], state["start"] = 0, obs[0:3].copy()
        target = obs[36:39] if state["t"] < goal_steps else state["start"] + [0.0, -0.1, 0.1]
        state["t"] += 1
        action = np.concatenate([np.clip(10.0 * (target - obs[0:3]), -1, 1), [0.0]])
        td["action"] = torch.as_tensor(action, dtype=torch.float32)
        return td

    return policy


@pytest.fixture
def make_mw_with(monkeypatch):
    """``make_mw_with(**options)("mw/<task>", ...)``: ``make_env`` with ``make_metaworld_base``
    options (``make_env`` has none of its own)."""

    def with_options(**options):
        monkeypatch.setattr(
            metaworld_module,
            "make_metaworld_base",
            functools.partial(metaworld_module.make_metaworld_base, **options),
        )
        return make_env

    return with_options


@pytest.fixture(scope="module")
def mw_state():
    return make_env("mw/reach-v3", seed=0)


def test_mw_state_keys_shapes(mw_state):
    env = mw_state
    assert torch.equal(env.action_spec.space.low, -torch.ones(4))
    assert torch.equal(env.action_spec.space.high, torch.ones(4))
    td = env.rollout(5)
    assert td["action"].dtype == torch.float32 and td["action"].shape == (5, 4)
    assert td["next", "reward"].dtype == torch.float32 and td["next", "reward"].shape == (5, 1)
    assert td["observation"].dtype == torch.float32 and td["observation"].shape == (5, 39)
    assert td["next", "success"].dtype == torch.bool
    assert td["next", "success"].shape == (5, 1)
    assert env.observation_spec["success"].dtype == torch.bool


def test_mw_episode_is_tdmpc2s_100_agent_steps_and_discount_095(mw_state):
    assert get_max_episode_steps(mw_state) == 100  # 200 env steps / action repeat 2
    td = mw_state.rollout(1000)
    assert td.shape == (100,)
    assert td["next", "truncated"][-1].item() and not td["next", "truncated"][:-1].any()
    assert not td["next", "terminated"].any()
    assert mw_state.base_env.unwrapped.curr_path_length == 200
    assert tdmpc_discount(get_max_episode_steps(mw_state)) == pytest.approx(0.95)  # (20-1)/20
    # the episode is 200 env steps whatever the action repeat, as TD-MPC2's time
    assert get_max_episode_steps(make_env("mw/reach-v3", action_repeat=1)) == 200


def test_mw_long_episode_is_one_option_away(make_mw_with):
    # Meta-World's max_path_length: 500 env steps
    env = make_mw_with(episode_env_steps=None)("mw/reach-v3", seed=0)
    assert get_max_episode_steps(env) == 250
    td = env.rollout(1000)
    assert td.shape == (250,) and td["next", "truncated"][-1].item()
    assert tdmpc_discount(250) == pytest.approx(0.98)
    with pytest.raises(ValueError, match=r"episode_env_steps must be in \[1, 500\]"):
        make_metaworld_base("reach-v3", episode_env_steps=501)


def test_mw_success_true_when_at_goal(mw_state):
    """Drive the hand to the goal (obs[36:39]) with a P-controller: success turns True."""
    env = mw_state
    td = env.reset()
    success = []
    for _ in range(60):
        obs = td["observation"].numpy()
        a = np.clip(10.0 * (obs[36:39] - obs[0:3]), -1, 1)
        out = _step(env, td, np.concatenate([a, [0.0]]))
        success.append(out["next", "success"].item())
        td = out["next"]
    assert not success[0] and any(success)


def test_mw_evaluation_counts_success_at_the_last_step_as_tdmpc2(make_mw_with):
    """TD-MPC2's eval appends the final step's ``info["success"]``: an episode that reached
    the goal and left it has failed; with ``episode_success="any"`` it has succeeded."""
    final = make_env("mw/reach-v3", seed=0)
    any_step = make_mw_with(episode_success="any")("mw/reach-v3", seed=0)
    assert final.episode_success == "final" and any_step.episode_success == "any"
    left = evaluate(final, _reach(goal_steps=40), episodes=1, max_steps=100)
    stayed = evaluate(final, _reach(goal_steps=100), episodes=1, max_steps=100)
    assert left.successes == [0.0] and stayed.successes == [1.0]
    assert evaluate(any_step, _reach(goal_steps=40), episodes=1, max_steps=100).successes == [1.0]
    with pytest.raises(ValueError, match=r"episode_success must be one of \['final', 'any'\]"):
        make_metaworld_base("reach-v3", episode_success="last")


def test_mw_seed_reproducible():
    def goals(env, n=3):  # goal position is obs[36:39], redrawn at each reset
        return torch.stack([env.reset()["observation"][36:39] for _ in range(n)])

    a = goals(make_env("mw/reach-v3", seed=3))
    other = make_env("mw/reach-v3", seed=4)
    assert torch.equal(a, goals(make_env("mw/reach-v3", seed=3)))
    assert not torch.equal(a[0], goals(other)[0])
    other.set_seed(3)  # same as building with seed=3 (Meta-World's reset ignores seed)
    assert torch.equal(a, goals(other))


def test_mw_pixels_from_tdmpc2s_camera():
    env = make_env("mw/reach-v3", obs_type="pixels", image_size=32, frame_stack=2)
    td = env.rollout(2)
    assert td["pixels"].shape == (2, 6, 32, 32) and td["pixels"].dtype == torch.uint8
    assert "observation" not in td.keys()  # noqa: SIM118 (TensorDict has no `in`)
    assert td["next", "success"].dtype == torch.bool
    # TD-MPC2 moves corner2 to (0.75, 0.075, 0.7): v3's corner4, corner2's view from there
    mw = env.base_env.unwrapped  # TorchRL's wrapper forwards attributes to the gym env
    assert mw.camera_name == "corner4"
    cam = {name: mw.model.camera(name).id for name in ("corner2", "corner4")}
    assert np.allclose(mw.model.cam_pos[cam["corner4"]], [0.75, 0.075, 0.7])
    assert np.allclose(mw.model.cam_quat[cam["corner4"]], mw.model.cam_quat[cam["corner2"]])
    assert np.allclose(mw.model.cam_fovy[cam["corner4"]], mw.model.cam_fovy[cam["corner2"]])
    wide = make_metaworld_base("reach-v3", obs_type="pixels", image_size=32, camera="corner2")[0]
    assert wide.unwrapped.camera_name == "corner2"
