import os

os.environ.setdefault("MUJOCO_GL", "egl")

import pytest
import torch
from tensordict import TensorDict

from tcwm_rl.models import TDMPCModelSize, make_tdmpc_world_model

torch.set_num_threads(1)  # tiny models: OpenMP sync costs more than a second thread gives

TINY = TDMPCModelSize(latent_dim=16, enc_dim=32, mlp_dim=32, num_q=3, num_bins=21)


@pytest.fixture
def tiny_size() -> TDMPCModelSize:
    return TINY


@pytest.fixture
def tiny_wm():
    torch.manual_seed(0)
    return make_tdmpc_world_model("observation", [5], 2, TINY)


def make_slice_batch(
    batch: int = 32,
    horizon: int = 3,
    obs_dim: int = 5,
    action_dim: int = 2,
    seed: int = 0,
    action_reward: bool = False,
) -> TensorDict:
    """A fixed batch of [B, T] transitions of a simple linear system with reward -|x|
    (or -|a - 0.5|^2 with ``action_reward``, whose best action is 0.5 everywhere)."""
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(batch, obs_dim, generator=g)
    action = torch.rand(batch, horizon, action_dim, generator=g) * 2 - 1
    mix = torch.randn(action_dim, obs_dim, generator=g) * 0.3
    observations, nexts, rewards = [], [], []
    for t in range(horizon):
        observations.append(obs)
        obs = 0.9 * obs + action[:, t] @ mix
        nexts.append(obs)
        if action_reward:
            rewards.append(-(action[:, t] - 0.5).pow(2).sum(-1, keepdim=True))
        else:
            rewards.append(-obs.abs().mean(-1, keepdim=True))
    return TensorDict(
        {
            "observation": torch.stack(observations, 1),
            "action": action,
            ("next", "observation"): torch.stack(nexts, 1),
            ("next", "reward"): torch.stack(rewards, 1),
            ("next", "terminated"): torch.zeros(batch, horizon, 1, dtype=torch.bool),
        },
        batch_size=[batch, horizon],
    )


@pytest.fixture
def slice_batch() -> TensorDict:
    return make_slice_batch()
