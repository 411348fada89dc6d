"""Meta-World v3 environments (``mw/<task>-v3``).

Built with ``gymnasium.make("Meta-World/MT1", env_name=..., seed=...)`` (one
task family, goals drawn from the 50 MT1 variations at each reset), then the same
action-repeat / pixel wrappers as plain gymnasium envs, then
``torchrl.envs.GymWrapper`` with an info reader for ``"success"``.

Episodes are TD-MPC2's (``envs/metaworld.py``, ``trainer/online_trainer.py``): 200 env steps
(its 100 agent steps of its fixed action repeat 2, where Meta-World's own limit is 500), the
camera its videos use (``corner2`` moved to (0.75, 0.075, 0.7): v3's ``corner4``, the same
pixels), and an episode succeeds when its last env step does (its evaluation reads the
final step's ``info["success"]``). ``make_metaworld_base``'s options restore the long
episode, the old camera and success at any step.
"""

from __future__ import annotations

import math
from typing import Any

import gymnasium
from torchrl.envs import GymWrapper

from tcwm_rl.envs.gym import SuccessInfoReader, wrap_gym
from tcwm_rl.envs.rendering import use_small_shadow_map

# TD-MPC2 moves corner2 to (0.75, 0.075, 0.7) (``model.cam_pos[2]``); v3's corner4 is that camera
MW_CAMERA = "corner4"
# TD-MPC2's episode: Timeout(100) agent steps of its action repeat 2
MW_EPISODE_ENV_STEPS = 200
EPISODE_SUCCESS: tuple[str, ...] = ("final", "any")


def metaworld_tasks() -> list[str]:
    """Registered Meta-World v3 task names (``"reach-v3"``, ``"assembly-v3"``, ...)."""
    import metaworld

    return sorted(metaworld.ALL_V3_ENVIRONMENTS)


def check_metaworld_task(task: str) -> None:
    """Checks that ``task`` is a registered Meta-World v3 task.

    Args:
        task: the task name (``"reach-v3"``, ...).

    Raises:
        ValueError: naming ``task`` and listing the v3 tasks if it is unknown.
    """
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

    Args:
        env: the Meta-World gymnasium env to wrap.
        task: its task name, for ``metaworld.MT1``.
        seed: the seed its goal set was drawn from (None: unknown).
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
    episode_env_steps: int | None = MW_EPISODE_ENV_STEPS,
    camera: str = MW_CAMERA,
    episode_success: str = "final",
) -> tuple[GymWrapper, int]:
    """Builds the TorchRL base env for ``mw/<task>`` (before transforms).

    Writes ``"observation"`` float64 ``[39]`` (state), ``"pixels"`` uint8
    ``[H, W, 3]`` (``camera``, flipped upright) for pixels/``record_pixels``,
    ``"reward"`` summed over sub-steps, ``"success"`` bool ``[1]`` (see
    ``episode_success``), ``"done"``/``"terminated"``/``"truncated"`` (truncated after
    ``episode_env_steps``). Reads ``"action"`` float32 ``[4]``. The base env's attribute
    ``episode_success`` tells evaluation how to read an episode's success.

    Args:
        task: a Meta-World v3 task name (``"reach-v3"``, ...).
        obs_type: ``"state"`` or ``"pixels"``.
        action_repeat: env steps per agent step.
        seed: seeds the task (its MT1 goal set and RNG).
        image_size: height = width of the ``"pixels"`` frame.
        record_pixels: with ``obs_type="state"``, also write ``"pixels"``.
        device: device of the output tensors.
        episode_env_steps: env steps per episode; TD-MPC2's 200 (100 agent steps at action
            repeat 2). ``None``: Meta-World's ``max_path_length``, 500 (250 agent steps).
        camera: the camera of pixel observations and videos; TD-MPC2's ``"corner4"``
            (``"corner2"``: the wider view used before).
        episode_success: ``"final"`` (TD-MPC2): ``"success"`` is the last sub-step's
            ``info["success"]``, and an episode succeeds when its last step does;
            ``"any"``: any sub-step's, and an episode succeeds when any step does.

    Returns:
        The env and the episode length in agent steps.

    Raises:
        ValueError: for an unknown task or ``episode_success``.
    """
    check_metaworld_task(task)
    if episode_success not in EPISODE_SUCCESS:
        raise ValueError(
            f"episode_success must be one of {list(EPISODE_SUCCESS)}, got {episode_success!r}"
        )
    import metaworld  # noqa: F401  (registers "Meta-World/*" ids)

    kwargs: dict[str, Any] = {}
    if obs_type == "pixels" or record_pixels:
        kwargs = {
            "render_mode": "rgb_array",
            "width": image_size,
            "height": image_size,
            "camera_name": camera,
        }
    env = gymnasium.make(
        "Meta-World/MT1", env_name=task, seed=seed, disable_env_checker=True, **kwargs
    )
    max_path_length = int(env.unwrapped.max_path_length)
    env_steps = max_path_length if episode_env_steps is None else int(episode_env_steps)
    if not 1 <= env_steps <= max_path_length:
        raise ValueError(
            f"episode_env_steps must be in [1, {max_path_length}] (Meta-World's "
            f"max_path_length), got {episode_env_steps!r}"
        )
    use_small_shadow_map(env.unwrapped.model)
    env = ReseedOnReset(env, task, seed)
    if env_steps < max_path_length:
        env = gymnasium.wrappers.TimeLimit(env, env_steps)
    base = wrap_gym(
        env,
        obs_type=obs_type,
        action_repeat=action_repeat,
        image_size=image_size,
        record_pixels=record_pixels,
        device=device,
        flip_vertical=True,
        success_over_repeats=episode_success == "any",
    )
    base.set_info_dict_reader(SuccessInfoReader())
    base.episode_success = episode_success
    return base, math.ceil(env_steps / action_repeat)
