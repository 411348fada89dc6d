"""A sparse-reward and two high-dimensional-action dm_control tasks of the TD-MPC papers as plain
env settings: each builds and steps with TD-MPC2's (default) and TD-MPC's (method=tdmpc, and one
pixel build with method=tdmpc_pixels's) env settings, and its action size decides TD-MPC2's extra
planner iterations."""

import functools

import pytest
import torch

from tcwm_rl.envs import get_max_episode_steps, make_env
from tcwm_rl.recipes import tdmpc
from tcwm_rl.recipes.config import compose_config
from tcwm_rl.recipes.tdmpc_settings import resolve_action_repeat

torch.set_num_threads(1)
# env -> (state size, action size); dm_control 1.0.x suite (dog since 1.0.0)
TASKS = {
    "dmc/cartpole-swingup_sparse": (5, 1),
    "dmc/humanoid-walk": (67, 21),
    "dmc/dog-run": (223, 38),
}
# method -> the action repeat of each task (TD-MPC2: 2; TD-MPC: cfgs/tasks/<domain>.yaml)
REPEATS = {
    "tdmpc2": {"dmc/cartpole-swingup_sparse": 2, "dmc/humanoid-walk": 2, "dmc/dog-run": 2},
    "tdmpc": {"dmc/cartpole-swingup_sparse": 8, "dmc/humanoid-walk": 2, "dmc/dog-run": 2},
}


def env_of(cfg):
    """The env as ``tdmpc.build`` makes it from ``cfg`` (one per setting: dog loads in ~3 s)."""
    return _env(cfg.env, cfg.obs, resolve_action_repeat(cfg), cfg.image_size, cfg.frame_stack)


@functools.cache
def _env(name: str, obs: str, repeat: int, image_size: int, frame_stack: int):
    return make_env(
        name,
        seed=0,
        obs_type=obs,
        action_repeat=repeat,
        image_size=image_size,
        frame_stack=frame_stack,
    )


@pytest.mark.parametrize("method", list(REPEATS))
@pytest.mark.parametrize("name", list(TASKS))
def test_the_task_builds_and_steps_with_the_methods_env_settings(name, method):
    cfg = compose_config(tdmpc.CONFIG_DIR, overrides=[f"method={method}", f"env={name}"])
    repeat = resolve_action_repeat(cfg)
    assert repeat == REPEATS[method][name]
    env = env_of(cfg)
    obs_dim, action_dim = TASKS[name]
    assert env.observation_spec["observation"].shape == (obs_dim,)
    assert env.action_spec.shape == (action_dim,)
    assert get_max_episode_steps(env) == 1000 // repeat
    td = env.rollout(4, break_when_any_done=False)
    assert td["next", "observation"].shape == (4, obs_dim)
    assert td["next", "reward"].shape == (4, 1) and td["next", "reward"].isfinite().all()
    assert not td["next", "done"].any()


def test_swingup_sparse_pays_whole_steps_only():
    # the sparse task pays 1 per physics step upright and centred: whole numbers summed over
    # the repeat, 0 while the pole hangs at the start; the dense swingup pays fractions
    sparse = make_env("dmc/cartpole-swingup_sparse", seed=0, action_repeat=8)
    dense = make_env("dmc/cartpole-swingup", seed=0, action_repeat=8)
    torch.manual_seed(0)
    rewards = sparse.rollout(10, break_when_any_done=False)["next", "reward"]
    assert torch.equal(rewards, rewards.round()) and (rewards == 0).all()
    dense_rewards = dense.rollout(10, break_when_any_done=False)["next", "reward"]
    assert not torch.equal(dense_rewards, dense_rewards.round())


@pytest.mark.parametrize("name", list(TASKS))
def test_the_action_size_decides_tdmpc2s_extra_iterations(name):
    _, action_dim = TASKS[name]
    tdmpc2 = compose_config(tdmpc.CONFIG_DIR, overrides=[f"env={name}", "model=5M"])
    extra = 2 if action_dim >= 20 else 0  # humanoid (21) and dog (38): +2; cartpole (1): none
    assert (
        tdmpc.planner_iterations(tdmpc2, action_dim)
        == tdmpc2.planner.iterations + extra
        == 6 + extra
    )
    told = compose_config(tdmpc.CONFIG_DIR, overrides=["method=tdmpc", f"env={name}"])
    reference = {"dmc/humanoid-walk": 12, "dmc/dog-run": 8}.get(name, 6)  # cfgs/tasks/*.yaml
    assert tdmpc.planner_iterations(told, action_dim) == reference


def test_humanoid_builds_and_steps_from_pixels_with_tdmpc_pixels():
    cfg = compose_config(
        tdmpc.CONFIG_DIR, overrides=["method=tdmpc_pixels", "env=dmc/humanoid-walk"]
    )
    env = env_of(cfg)
    assert env.observation_spec["pixels"].shape == (9, 84, 84)  # 3 frames x RGB, 84 px
    td = env.rollout(2, break_when_any_done=False)
    frames = td["next", "pixels"]
    assert frames.dtype == torch.uint8 and frames.shape == (2, 9, 84, 84) and frames.any()
    assert env.action_spec.shape == (21,)
