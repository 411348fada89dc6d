"""Meta-World v3 environments (``mw/<task>-v3``).

Built with ``gymnasium.make("Meta-World/MT1", env_name=..., seed=...)`` (one
task family, goals drawn from the 50 MT1 variations at each reset), then the same
action-repeat / pixel wrappers as plain gymnasium envs, then
``torchrl.envs.GymWrapper`` with an info reader for ``"success"``.
"""

from __future__ import annotations

import math
from typing import Any

import gymnasium
from torchrl.envs import GymWrapper

from tcwm_rl.envs.gym import SuccessInfoReader, wrap_gym
from tcwm_rl.envs.rendering import use_small_shadow_map

MW_CAMERA = "corner2"


def metaworld_tasks() -> list[str]:
    """Registered Meta-World v3 task names (``"reach-v3"``, ``"assembly-v3"``, ...)."""
    import metaworld

    return sorted(metaworld.ALL_V3_ENVIRONMENTS)


def check_metaworld_task(task: str) -> None:
    """Raises ``ValueError`` naming ``task`` and listing the v3 tasks if it is unknown."""
    tasks = metaworld_tasks()
    if task not in tasks:
        raise ValueError(
            f"Unknown Meta-World task {task!r} (from {'mw/' + task!r}). "
            f"Valid tasks (use 'mw/<task>'): {tasks}"
        )


class ReseedOnReset(gymnasium.Wrapper):
    """Makes ``reset(seed=s)`` reseed Meta-World like building it with ``seed=s``.

    Meta-World's ``reset`` ignores ``seed``. With a seed, this redraws the MT1 goal
    set (50 variations) from ``s`` if ``s`` differs from the one in use (about 1 s),
    and reseeds the RNG that picks one of them at each reset
    (``unwrapped.seed(s)``).
    """

    def __init__(self, env: gymnasium.Env, task: str, seed: int | None):
        super().__init__(env)
        self._task = task
        self._task_seed = seed

    def _task_selector(self) -> gymnasium.Env:
        env = self.env
        while not hasattr(env, "tasks"):
            env = env.env  # AttributeError past the base env: MT1 layout changed
        return env

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[Any, dict]:
        if seed is not None:
            if seed != self._task_seed:
                import metaworld

                self._task_selector().tasks = metaworld.MT1(self._task, seed=seed).train_tasks
                self._task_seed = seed
            self.env.unwrapped.seed(seed)
        return self.env.reset(seed=seed, options=options)


def make_metaworld_base(
    task: str,
    *,
    obs_type: str = "state",
    action_repeat: int = 2,
    seed: int = 0,
    image_size: int = 64,
    record_pixels: bool = False,
    device: str = "cpu",
) -> tuple[GymWrapper, int]:
    """Builds the TorchRL base env for ``mw/<task>`` (before transforms).

    Writes ``"observation"`` float64 ``[39]`` (state), ``"pixels"`` uint8
    ``[H, W, 3]`` (camera ``corner2``, flipped upright) for pixels/``record_pixels``,
    ``"reward"`` summed over sub-steps, ``"success"`` bool ``[1]`` (any sub-step
    succeeded), ``"done"``/``"terminated"``/``"truncated"`` (truncated at the
    env's ``max_path_length`` = 500 env steps). Reads ``"action"`` float32 ``[4]``.

    Returns:
        The env and the episode length in agent steps.
    """
    check_metaworld_task(task)
    import metaworld  # noqa: F401  (registers "Meta-World/*" ids)

    kwargs: dict[str, Any] = {}
    if obs_type == "pixels" or record_pixels:
        kwargs = {
            "render_mode": "rgb_array",
            "width": image_size,
            "height": image_size,
            "camera_name": MW_CAMERA,
        }
    env = gymnasium.make(
        "Meta-World/MT1", env_name=task, seed=seed, disable_env_checker=True, **kwargs
    )
    env_steps = int(env.unwrapped.max_path_length)
    use_small_shadow_map(env.unwrapped.model)
    env = ReseedOnReset(env, task, seed)
    base = wrap_gym(
        env,
        obs_type=obs_type,
        action_repeat=action_repeat,
        image_size=image_size,
        record_pixels=record_pixels,
        device=device,
        flip_vertical=True,
    )
    base.set_info_dict_reader(SuccessInfoReader())
    return base, math.ceil(env_steps / action_repeat)
