"""Goal-conditioned pixel environments (observation + goal image): ``make_goal_env``.

Each entry of :data:`GOAL_ENV_CONSTRUCTORS` builds a gymnasium env with a
``spaces.Dict`` observation ``"pixels"``, ``"proprio"``, ``"goal_pixels"``,
``"goal_proprio"``, an ``info["success"]`` and a ``max_episode_steps`` attribute. Its
module (and the simulator suite it needs) is imported when the env is first looked up.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Mapping
from functools import partial
from types import ModuleType
from typing import Any

import gymnasium
from torchrl.envs import Compose, GymWrapper, InitTracker, PermuteTransform, TransformedEnv

from tcwm_rl.envs.gym import SuccessInfoReader
from tcwm_rl.utils import LazyRegistry, require

# Goal env name -> (the module defining it, its class, (suite package, extra) it needs).
_GOAL_ENV_SOURCES: dict[str, tuple[str, str, tuple[str, str] | None]] = {
    "tworoom": ("tcwm_rl.envs.tworoom", "TwoRoomEnv", None),
    "pusht": ("tcwm_rl.envs.pusht", "PushTGoalEnv", ("gym_pusht", "pusht")),
    "reacher": ("tcwm_rl.envs.reacher", "ReacherGoalEnv", ("dm_control", "dmc")),
    "cube": ("tcwm_rl.envs.cube", "CubeGoalEnv", ("ogbench", "cube")),
}


def goal_env_module(name: str) -> ModuleType:
    """The module of goal env ``name``, imported now.

    Args:
        name: one of :data:`GOAL_ENVS`.

    Returns:
        The imported module.

    Raises:
        ImportError: naming the extra to install when its suite is missing.
    """
    module, _, suite = _GOAL_ENV_SOURCES[name]
    if suite is not None:
        require(*suite, f"goal env {name!r}")
    return importlib.import_module(module)


def _goal_env_class(name: str) -> Callable[..., gymnasium.Env]:
    return getattr(goal_env_module(name), _GOAL_ENV_SOURCES[name][1])


GOAL_ENV_CONSTRUCTORS: Mapping[str, Callable[..., gymnasium.Env]] = LazyRegistry(
    {name: partial(_goal_env_class, name) for name in _GOAL_ENV_SOURCES}
)
GOAL_ENVS: tuple[str, ...] = tuple(GOAL_ENV_CONSTRUCTORS)


def make_goal_gym_env(
    name: str, image_size: int = 64, seed: int | None = None, **kwargs: Any
) -> gymnasium.Env:
    """Builds the raw gymnasium env ``name`` (keyword arguments go to its constructor).

    With a ``seed``, the env is reset once with it (seeding its RNG).

    Args:
        name: one of :data:`GOAL_ENVS`.
        image_size: rendered height = width.
        seed: if given, the env is reset once with it; None: no reset.
        **kwargs: further keyword arguments for the env's constructor.

    Returns:
        The gymnasium env.

    Raises:
        ValueError: for a name not in :data:`GOAL_ENVS`, or a bad argument.
    """
    if name not in GOAL_ENV_CONSTRUCTORS:
        raise ValueError(f"Unknown goal env name {name!r}; valid names: {list(GOAL_ENVS)}")
    env = GOAL_ENV_CONSTRUCTORS[name](image_size=image_size, **kwargs)
    if seed is not None:
        env.reset(seed=seed)
    return env


def make_goal_env(
    name: str, image_size: int = 64, seed: int = 0, device: str = "cpu", **kwargs: Any
) -> TransformedEnv:
    """Builds goal env ``name`` as a TorchRL env (keyword arguments go to its constructor).

    TensorDict keys written (root after reset, under ``"next"`` after a step):
    ``"pixels"`` and ``"goal_pixels"`` uint8 ``[3, H, W]``; ``"proprio"`` and
    ``"goal_proprio"`` float32 ``[P]`` (``P`` = 2 for tworoom and pusht, 6 for
    reacher and cube); ``"success"`` bool ``[1]``; ``"reward"``
    float32 ``[1]``; ``"done"``/``"terminated"``/``"truncated"`` bool ``[1]``;
    ``"is_init"`` bool ``[1]``. Reads ``"action"`` float32 ``[A]`` in [-1, 1] (``A`` = 5
    for cube, else 2).

    The returned env has plain attributes ``max_episode_steps``, ``action_repeat``
    (1) and ``env_name``, as :func:`tcwm_rl.envs.make_env` sets them.

    Args:
        name: one of :data:`GOAL_ENVS`.
        image_size: rendered height = width.
        seed: seeds the env (``env.set_seed(seed)``).
        device: device of the output tensors.
        **kwargs: further keyword arguments for the env's constructor.

    Returns:
        The TorchRL env.

    Raises:
        ValueError: for a name not in :data:`GOAL_ENVS`, or a bad argument.
    """
    gym_env = make_goal_gym_env(name, image_size=image_size, **kwargs)
    base = GymWrapper(gym_env, device=device)
    base.set_info_dict_reader(SuccessInfoReader())
    transforms = Compose(
        PermuteTransform((-1, -3, -2), in_keys=["pixels", "goal_pixels"]), InitTracker()
    )
    env = TransformedEnv(base, transforms)
    # Plain attributes on the base env; TransformedEnv forwards attribute access.
    base.max_episode_steps = int(gym_env.max_episode_steps)
    base.action_repeat = 1
    base.env_name = name
    env.set_seed(seed)
    return env
