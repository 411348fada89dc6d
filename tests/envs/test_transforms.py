"""Tests for tcwm_rl.envs.transforms: the contract transforms of make_env."""

import gymnasium as gym
import numpy as np
import pytest
import torch

from tcwm_rl.envs import make_env

FLOAT64_ID = "tcwm-test/Float64Obs-v0"


class Float64Obs(gym.Env):
    """A float64 observation (as Meta-World's and many gymnasium envs' are) and reward."""

    observation_space = gym.spaces.Box(-10, 10, (3,), np.float64)
    action_space = gym.spaces.Box(-1, 1, (1,), np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return np.full(3, 0.1, np.float64), {}

    def step(self, action):
        self.t += 1
        return np.full(3, 0.1 + self.t, np.float64), np.float64(0.5), False, False, {}


@pytest.fixture(scope="module")
def float64_env():
    gym.register(FLOAT64_ID, entry_point=Float64Obs, max_episode_steps=10)
    yield make_env(FLOAT64_ID, action_repeat=1)
    gym.registry.pop(FLOAT64_ID)


def test_float64_observation_is_float32_at_the_boundary(float64_env):
    assert float64_env.base_env.observation_spec["observation"].dtype == torch.float64
    assert float64_env.observation_spec["observation"].dtype == torch.float32
    td = float64_env.rollout(3)
    for key in ("observation", ("next", "observation"), ("next", "reward")):
        assert td[key].dtype == torch.float32, key
    expected = torch.tensor([[1.1] * 3, [2.1] * 3, [3.1] * 3])
    torch.testing.assert_close(td["next", "observation"], expected)
