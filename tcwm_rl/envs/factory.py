"""``make_env``: one factory for every environment family used by the recipes.

A family's suite (dm_control, Meta-World) and its module here are imported when an env of
that family is built, so importing this factory needs neither.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from typing import Any

from torchrl.envs import EnvBase, ParallelEnv, TransformedEnv

from tcwm_rl.envs.gym import make_gym_base
from tcwm_rl.envs.multitask import is_multitask, make_multitask_env
from tcwm_rl.envs.transforms import contract_transforms
from tcwm_rl.utils import require

# Valid family prefixes of an env name ("<family>/<rest>"). A name without a known
# prefix is a plain gymnasium id; "gym/<id>" is accepted too.
ENV_FAMILIES: tuple[str, ...] = ("dmc", "mw", "gym")
OBS_TYPES: tuple[str, ...] = ("state", "pixels", "state+pixels")
# The observation keys of each obs_type, in the order a fused encoder reads them.
OBS_KEYS: dict[str, tuple[str, ...]] = {
    "state": ("observation",),
    "pixels": ("pixels",),
    "state+pixels": ("observation", "pixels"),
}
PIXEL_OBS_TYPES: tuple[str, ...] = ("pixels", "state+pixels")  # stacked frames observed
# The families that render a state+pixels observation (proprioception beside a camera).
STATE_PIXELS_FAMILIES: tuple[str, ...] = ("dmc",)


def parse_env_name(name: str) -> tuple[str, str]:
    """Splits ``name`` into ``(family, rest)``.

    ``"dmc/cartpole-swingup"`` -> ``("dmc", "cartpole-swingup")``,
    ``"mw/reach-v3"`` -> ``("mw", "reach-v3")``, ``"Pendulum-v1"`` and
    ``"gym/Pendulum-v1"`` -> ``("gym", "Pendulum-v1")``.

    Args:
        name: the env name, with or without a ``<family>/`` prefix.

    Returns:
        ``(family, rest)``.

    Raises:
        ValueError: for an unknown ``<family>/`` prefix that is not a registered
            gymnasium id either (gymnasium ids may have namespaces, e.g. ``ALE/...``).
    """
    prefix, sep, rest = name.partition("/")
    if sep and prefix in ENV_FAMILIES:
        return prefix, rest
    if sep:
        import gymnasium

        if name not in gymnasium.envs.registration.registry:
            raise ValueError(
                f"Unknown env family {prefix!r} in {name!r}: valid families are "
                f"{list(ENV_FAMILIES)} ('dmc/<domain>-<task>', 'mw/<task>-v3', "
                "'gym/<id>' or a bare gymnasium id), and it is not a registered "
                "gymnasium id either."
            )
    return "gym", name


def make_env(
    name: str | Sequence[str],
    *,
    obs_type: str = "state",
    action_repeat: int = 2,
    seed: int = 0,
    image_size: int = 64,
    frame_stack: int = 3,
    record_pixels: bool = False,
    video_size: int = 256,
    camera: int | str | None = None,
    device: str = "cpu",
) -> TransformedEnv:
    """Builds an environment with the package's data contract.

    Args:
        name: ``"dmc/<domain>-<task>"``, ``"mw/<task>-v3"`` or a gymnasium id; several tasks
            as one env (``envs/multitask.py``: ``MultiTaskEnv``, task ``i`` seeded
            ``seed + i``): a list of names or a task set (``"mw/mt10"``).
        obs_type: ``"state"``, ``"pixels"`` or ``"state+pixels"`` (dm_control only: the
            state vector and the camera's frames, both rendered from the same agent step).
        action_repeat: physics/env steps per agent step (rewards summed; pixels
            rendered once per agent step).
        seed: seeds the task RNG; same as calling ``env.set_seed(seed)``.
        image_size: height = width of the pixel observation.
        frame_stack: frames stacked on the channel dim in ``"pixels"`` and
            ``"state+pixels"`` modes.
        record_pixels: with ``obs_type="state"``, also write a single uint8 frame
            ``"pixels"`` ``[3, video_size, video_size]`` (for videos; the policy ignores
            it), from a camera that keeps the body in view (dm_control: see
            ``dmc.VIDEO_CAMERAS``), rendered once per agent step.
        video_size: height = width of the ``record_pixels`` frame (not of
            ``image_size``'s pixel observation).
        camera: dm_control only, the pixel observation's camera (``"pixels"``,
            ``"state+pixels"``): a camera name of the domain's model or its index; None:
            the per-domain default (``dmc.default_camera``: quadruped's ``egocentric``
            for ``"state+pixels"``).
        device: device of the output tensors.

    TensorDict keys written (root after reset, under ``"next"`` after a step):
    ``"observation"`` float32 ``[obs_dim]`` (state) or ``"pixels"`` uint8
    ``[3 * frame_stack, H, W]`` (pixels), both for state+pixels; ``"reward"`` float32 ``[1]``;
    ``"done"``/``"terminated"``/``"truncated"`` bool ``[1]``; ``"is_init"`` bool
    ``[1]``; for Meta-World ``"success"`` bool ``[1]``. Reads ``"action"`` float32
    ``[action_dim]`` in [-1, 1].

    The returned env has plain attributes ``max_episode_steps`` (episode length in
    agent steps), ``action_repeat``, ``env_name``, ``family`` and ``obs_type``
    (also through :func:`get_max_episode_steps` / :func:`get_action_repeat`).

    Returns:
        The TorchRL env.

    Raises:
        ValueError: unknown family / domain / task / gymnasium id / obs_type / camera,
            ``"state+pixels"`` or a camera outside dm_control, a camera without a pixel
            observation, or a bad numeric argument; the message names the value and the
            valid ones.
    """
    if is_multitask(name):
        return make_multitask_env(
            name,
            obs_type=obs_type,
            action_repeat=action_repeat,
            seed=seed,
            image_size=image_size,
            frame_stack=frame_stack,
            record_pixels=record_pixels,
            video_size=video_size,
            camera=camera,
            device=device,
        )
    if obs_type not in OBS_TYPES:
        raise ValueError(f"Unknown obs_type {obs_type!r}; valid obs_types: {list(OBS_TYPES)}")
    for arg, value in (
        ("action_repeat", action_repeat),
        ("image_size", image_size),
        ("frame_stack", frame_stack),
        ("video_size", video_size),
    ):
        if int(value) != value or value < 1:
            raise ValueError(f"{arg} must be a positive integer, got {value!r}")

    family, rest = parse_env_name(name)
    if obs_type == "state+pixels" and family not in STATE_PIXELS_FAMILIES:
        raise ValueError(
            f"obs_type 'state+pixels' (env {name!r}, family {family!r}) renders dm_control's "
            f"cameras only: valid families {list(STATE_PIXELS_FAMILIES)} ('dmc/<domain>-<task>'); "
            f"for {family!r} use obs_type 'state' or 'pixels'."
        )
    if camera is not None and (family != "dmc" or obs_type not in PIXEL_OBS_TYPES):
        raise ValueError(
            f"camera={camera!r} picks the pixel observation's dm_control camera: it needs a "
            f"'dmc/' env and obs_type in {list(PIXEL_OBS_TYPES)}, got env {name!r} with "
            f"obs_type {obs_type!r}; leave camera None."
        )
    pixel_obs = obs_type in PIXEL_OBS_TYPES
    common: dict[str, Any] = {
        "obs_type": obs_type,
        "action_repeat": action_repeat,
        # the size of the one frame rendered: the observation's, or the video's
        "image_size": image_size if pixel_obs else video_size,
        "record_pixels": record_pixels,
        "device": device,
    }
    if family == "dmc":
        require("dm_control", "dmc", f"env {name!r}")
        from tcwm_rl.envs.dmc import make_dmc_base

        base, episode_steps = make_dmc_base(rest, seed=seed, camera=camera, **common)
    elif family == "mw":
        require("metaworld", "metaworld", f"env {name!r}")
        from tcwm_rl.envs.metaworld import make_metaworld_base

        base, episode_steps = make_metaworld_base(rest, seed=seed, **common)
    else:
        base, episode_steps = make_gym_base(rest, **common)

    pixels = pixel_obs or record_pixels
    env = TransformedEnv(
        base, contract_transforms(base, obs_type=obs_type, frame_stack=frame_stack, pixels=pixels)
    )
    # Plain attributes on the base env; TransformedEnv forwards attribute access.
    base.max_episode_steps = int(episode_steps)
    base.action_repeat = int(action_repeat)
    base.env_name = name
    base.family = family
    base.obs_type = obs_type
    env.set_seed(seed)
    return env


def make_batched_env(
    name: str, num_workers: int, *, seed: int, num_threads: int, **kwargs: Any
) -> EnvBase:
    """``num_workers`` envs stepped as one batch ``[num_workers]``: TorchRL's ``ParallelEnv``
    of ``make_env(name, seed=seed + i, **kwargs)`` (worker ``i``), each in its own spawned
    process (a forked one would share this process's GL context); 1: ``make_env`` itself.

    Args:
        name: a single-task env name (``make_env``'s).
        num_workers: the envs (processes) of the batch.
        seed: worker ``i``'s seed is ``seed + i``.
        num_threads: this process's torch threads, kept (``ParallelEnv`` would set cores minus
            workers); each worker runs 1.
        **kwargs: ``make_env``'s other arguments.

    Returns:
        The env, or the ``ParallelEnv`` (its batch: one env per worker).

    Raises:
        ValueError: if ``num_workers`` < 1 or ``name`` names several tasks.
    """
    if num_workers < 1:
        raise ValueError(f"make_batched_env: num_workers must be >= 1, got {num_workers}.")
    if num_workers == 1:
        return make_env(name, seed=seed, **kwargs)
    if is_multitask(name):
        raise ValueError(
            f"make_batched_env: {name!r} names several tasks, which take turns in one env; "
            "batch a single-task env."
        )
    builders = [
        functools.partial(make_env, name, seed=seed + i, **kwargs) for i in range(num_workers)
    ]
    return ParallelEnv(
        num_workers,
        builders,
        mp_start_method="spawn",
        num_threads=num_threads,
        device=kwargs.get("device", "cpu"),
    )


def _find_attr(env: EnvBase, attr: str) -> Any:
    from torchrl.envs.batched_envs import BatchedEnvBase

    if isinstance(env, BatchedEnvBase):
        # Workers of a ParallelEnv live in other processes: build one env from
        # the first worker's constructor (all workers share name/action repeat).
        one = env.create_env_fn[0](**env.create_env_kwargs[0])
        try:
            return _find_attr(one, attr)
        finally:
            one.close()
    return getattr(env, attr)


def get_max_episode_steps(env: EnvBase) -> int:
    """Episode length in agent steps (env steps = agent steps x action repeat).

    Works on an env from :func:`make_env`, and on a ``ParallelEnv``/``SerialEnv``
    of them (by building one worker env).

    Args:
        env: an env from :func:`make_env`, or a ``ParallelEnv``/``SerialEnv`` of them.

    Returns:
        The episode length in agent steps.
    """
    return int(_find_attr(env, "max_episode_steps"))


def get_action_repeat(env: EnvBase) -> int:
    """Number of env/physics steps per agent step.

    Args:
        env: an env from :func:`make_env`, or a ``ParallelEnv``/``SerialEnv`` of them.

    Returns:
        The action repeat.
    """
    return int(_find_attr(env, "action_repeat"))
