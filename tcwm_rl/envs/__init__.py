"""Environment factory: dm_control, Meta-World v3 and gymnasium behind one data contract.

See :func:`make_env`.
"""

import os

# Must happen before anything imports mujoco: EGL renders headless (through Mesa
# on CPU-only machines); osmesa/glfw do not work here.
os.environ.setdefault("MUJOCO_GL", "egl")

from tcwm_rl.envs.factory import (
    ENV_FAMILIES,
    OBS_TYPES,
    get_action_repeat,
    get_max_episode_steps,
    make_batched_env,
    make_env,
    parse_env_name,
)
from tcwm_rl.envs.goal import GOAL_ENVS, make_goal_env, make_goal_gym_env
from tcwm_rl.envs.tworoom import TwoRoomEnv, TwoRoomGeometry, tworoom_expert

__all__ = [
    "ENV_FAMILIES",
    "GOAL_ENVS",
    "OBS_TYPES",
    "TwoRoomEnv",
    "TwoRoomGeometry",
    "get_action_repeat",
    "get_max_episode_steps",
    "make_batched_env",
    "make_env",
    "make_goal_env",
    "make_goal_gym_env",
    "parse_env_name",
    "tworoom_expert",
]
