"""Plain gymnasium environments (any registered id, e.g. ``Pendulum-v1``).

Action repeat (gymnasium's ``RepeatAction`` over :class:`SuccessOverRepeats`) and pixel
rendering are gymnasium wrappers placed *below* ``torchrl.envs.GymWrapper``: the repeat loop
runs first and the frame is rendered once per agent step (TorchRL's ``frame_skip`` would
render on every sub-step). Meta-World and the goal envs reuse these wrappers and
:class:`SuccessInfoReader`.
"""

from __future__ import annotations

import difflib
import math
from typing import Any

import gymnasium
import numpy as np
import torch
import torch.nn.functional as F
from gymnasium import spaces
from tensordict import TensorDictBase
from torchrl.data import Categorical, Composite
from torchrl.envs import GymWrapper
from torchrl.envs.gym_like import BaseInfoDictReader

from tcwm_rl.envs.rendering import close_at_exit, keep_egl_display_at_exit, make_gym_context_current

# Episode length (env steps) used for gymnasium ids registered without a time limit.
DEFAULT_MAX_EPISODE_STEPS = 1000


def resize_frame(frame: np.ndarray, size: int) -> np.ndarray:
    """Resizes an ``[H, W, 3]`` uint8 frame to ``[size, size, 3]`` (bilinear, antialiased).

    Uses ``torch.nn.functional.interpolate`` (torchvision is not available here).

    Args:
        frame: the uint8 frame ``[H, W, 3]``.
        size: the output height = width.

    Returns:
        The uint8 frame ``[size, size, 3]`` (``frame`` itself if already that size).
    """
    if frame.shape[0] == size and frame.shape[1] == size:
        return frame
    x = torch.from_numpy(np.ascontiguousarray(frame)).permute(2, 0, 1)[None].float()
    x = F.interpolate(x, size=(size, size), mode="bilinear", antialias=True, align_corners=False)
    return x[0].permute(1, 2, 0).round().clamp_(0, 255).to(torch.uint8).numpy()


class SuccessOverRepeats(gymnasium.Wrapper):
    """Makes ``info["success"]`` the OR over the sub-steps of one agent step.

    Sits below gymnasium's ``RepeatAction(num_repeats)``, which returns the last sub-step's
    info: each sub-step's ``info["success"]`` becomes ``True`` when it or an earlier
    sub-step of the same agent step succeeded. An agent step is ``num_repeats`` sub-steps
    (fewer when the episode ends: the reset after it starts afresh). An info without
    ``"success"`` passes unchanged.

    Args:
        env: the gymnasium env to wrap.
        num_repeats: sub-steps per agent step (``RepeatAction``'s ``num_repeats``).
    """

    def __init__(self, env: gymnasium.Env, num_repeats: int):
        super().__init__(env)
        self._num_repeats = int(num_repeats)
        self._sub_step, self._success = 0, False

    def reset(self, **kwargs: Any) -> tuple[Any, dict]:
        self._sub_step, self._success = 0, False
        return self.env.reset(**kwargs)

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        if "success" in info:
            self._success = self._success or bool(info["success"])
            info = {**info, "success": self._success}
        self._sub_step += 1
        if self._sub_step == self._num_repeats:  # the agent step is done
            self._sub_step, self._success = 0, False
        return obs, reward, terminated, truncated, info


def repeat_action(
    env: gymnasium.Env, repeat: int, success_over_repeats: bool = True
) -> gymnasium.Env:
    """Each action ``repeat`` times (gymnasium's ``RepeatAction``).

    Rewards summed, stops at termination or truncation, last sub-step's observation and info,
    except ``info["success"]``: any sub-step's (:class:`SuccessOverRepeats`), or with
    ``success_over_repeats=False`` the last sub-step's too.

    Args:
        env: the gymnasium env to wrap.
        repeat: sub-steps per agent step.
        success_over_repeats: make ``info["success"]`` any sub-step's, not the last one's.

    Returns:
        The wrapped env.
    """
    if success_over_repeats:
        env = SuccessOverRepeats(env, repeat)
    return gymnasium.wrappers.RepeatAction(env, int(repeat))


class SuccessInfoReader(BaseInfoDictReader):
    """Writes ``info["success"]`` as a bool tensor of shape ``[1]`` under ``"success"``.

    Meta-World and the goal envs report success as a Python float or bool, which TorchRL's
    ``default_info_dict_reader`` cannot write. Missing (e.g. at reset) -> ``False``.
    After a step the value lands at ``("next", "success")``.
    """

    def __call__(self, info_dict: dict[str, Any], tensordict: TensorDictBase) -> TensorDictBase:
        success = bool(info_dict.get("success", False))
        tensordict.set("success", torch.tensor([success], device=tensordict.device))
        return tensordict

    @property
    def info_spec(self) -> Composite:
        return Composite(success=Categorical(2, shape=(1,), dtype=torch.bool), shape=())


class PixelObservation(gymnasium.ObservationWrapper):
    """Replaces the observation by a dict with a rendered ``"pixels"`` frame.

    The env must have ``render_mode="rgb_array"``. The dict is
    ``{"pixels": uint8 [size, size, 3]}``, plus ``{"observation": state}`` when
    ``keep_state``. ``flip_vertical`` undoes cameras that render upside down
    (Meta-World's corner cameras).

    Args:
        env: the gymnasium env to wrap (``render_mode="rgb_array"``).
        size: height = width of the ``"pixels"`` frame.
        keep_state: also keep the state under ``"observation"``.
        flip_vertical: flip the rendered frame upside down.

    Raises:
        ValueError: if the env's ``render_mode`` is not ``"rgb_array"``.
    """

    def __init__(
        self,
        env: gymnasium.Env,
        size: int,
        keep_state: bool = False,
        flip_vertical: bool = False,
    ):
        super().__init__(env)
        if env.render_mode != "rgb_array":
            raise ValueError(
                f"PixelObservation needs render_mode='rgb_array', got {env.render_mode!r}"
            )
        self._size = int(size)
        self._keep_state = keep_state
        self._flip = flip_vertical
        self._exit_hook = False
        obs_spaces: dict[str, spaces.Space] = {}
        if keep_state:
            obs_spaces["observation"] = env.observation_space
        obs_spaces["pixels"] = spaces.Box(0, 255, (self._size, self._size, 3), np.uint8)
        self.observation_space = spaces.Dict(obs_spaces)

    def render_frame(self) -> np.ndarray:
        """Renders the current frame as a ``[size, size, 3]`` uint8 array."""
        make_gym_context_current(self.env)  # another renderer may have switched it
        frame = np.asarray(self.env.render())[..., :3]
        if not self._exit_hook:  # the renderer exists now (see rendering.py)
            close_at_exit(self.env)
            keep_egl_display_at_exit()
            self._exit_hook = True
        if self._flip:
            frame = frame[::-1]
        frame = resize_frame(frame, self._size)
        return np.ascontiguousarray(frame, dtype=np.uint8)

    def observation(self, observation: Any) -> dict[str, Any]:
        out: dict[str, Any] = {}
        if self._keep_state:
            out["observation"] = observation
        out["pixels"] = self.render_frame()
        return out


def check_gym_id(env_id: str) -> None:
    """Checks that ``env_id`` is a registered gymnasium id.

    Args:
        env_id: the gymnasium id.

    Raises:
        ValueError: if ``env_id`` is not a registered gymnasium id (with close matches).
    """
    registry = gymnasium.envs.registration.registry
    if env_id not in registry:
        close = difflib.get_close_matches(env_id, list(registry.keys()), n=5, cutoff=0.5)
        raise ValueError(
            f"{env_id!r} is not a registered gymnasium id. Close matches: {close}. "
            "Use 'dmc/<domain>-<task>' for dm_control, 'mw/<task>-v3' for Meta-World, "
            "or any id of gymnasium.envs.registry."
        )


def wrap_gym(
    env: gymnasium.Env,
    *,
    obs_type: str,
    action_repeat: int,
    image_size: int,
    record_pixels: bool,
    device: str,
    flip_vertical: bool = False,
    success_over_repeats: bool = True,
) -> GymWrapper:
    """Adds action repeat (+ pixels) below a ``GymWrapper``.

    Writes ``"observation"`` (native dtype, flat) for ``obs_type="state"``,
    ``"pixels"`` uint8 ``[H, W, 3]`` for ``obs_type="pixels"`` or ``record_pixels``,
    ``"reward"`` summed over the sub-steps, ``"done"``/``"terminated"``/``"truncated"``.
    Reads ``"action"`` in the native bounds. ``info["success"]`` is any sub-step's, or the
    last one's with ``success_over_repeats=False`` (:func:`repeat_action`).

    Args:
        env: the gymnasium env (continuous ``Box`` actions; observations flattened if needed).
        obs_type: ``"state"`` or ``"pixels"``.
        action_repeat: sub-steps per agent step.
        image_size: height = width of the ``"pixels"`` frame.
        record_pixels: with ``obs_type="state"``, also write ``"pixels"``.
        device: device of the output tensors.
        flip_vertical: flip the rendered frames upside down.
        success_over_repeats: make ``info["success"]`` any sub-step's, not the last one's.

    Returns:
        The ``GymWrapper``.

    Raises:
        ValueError: if the action space is not a continuous ``Box``.
    """
    if not isinstance(env.action_space, spaces.Box):  # make_env raises ValueError only
        raise ValueError(  # noqa: TRY004
            f"Only continuous (Box) action spaces are supported, got {env.action_space}"
        )
    if not isinstance(env.observation_space, spaces.Box) or len(env.observation_space.shape) != 1:
        env = gymnasium.wrappers.FlattenObservation(env)
    env = repeat_action(env, action_repeat, success_over_repeats)
    if obs_type == "pixels" or record_pixels:
        env = PixelObservation(
            env, image_size, keep_state=obs_type == "state", flip_vertical=flip_vertical
        )
    return GymWrapper(env, device=device)


def make_gym_base(
    env_id: str,
    *,
    obs_type: str = "state",
    action_repeat: int = 2,
    image_size: int = 64,
    record_pixels: bool = False,
    device: str = "cpu",
) -> tuple[GymWrapper, int]:
    """Builds the TorchRL base env for a gymnasium id (before transforms).

    Keys as in ``wrap_gym``. Seeding is left to ``env.set_seed`` (which calls
    ``reset(seed=...)``). Pixels are rendered with ``render_mode="rgb_array"``
    (``width``/``height`` are passed when the env accepts them, else the frame is
    resized). Ids registered without a time limit get ``DEFAULT_MAX_EPISODE_STEPS``.

    Args:
        env_id: a registered gymnasium id.
        obs_type: ``"state"`` or ``"pixels"``.
        action_repeat: sub-steps per agent step.
        image_size: height = width of the ``"pixels"`` frame.
        record_pixels: with ``obs_type="state"``, also write ``"pixels"``.
        device: device of the output tensors.

    Returns:
        The env and the episode length in agent steps.

    Raises:
        ValueError: if ``env_id`` is not a registered gymnasium id.
    """
    check_gym_id(env_id)
    make_kwargs: dict[str, Any] = {"disable_env_checker": True}
    spec = gymnasium.spec(env_id)
    if spec.max_episode_steps is None:
        make_kwargs["max_episode_steps"] = DEFAULT_MAX_EPISODE_STEPS
    if obs_type == "pixels" or record_pixels:
        make_kwargs["render_mode"] = "rgb_array"
        try:
            env = gymnasium.make(env_id, width=image_size, height=image_size, **make_kwargs)
        except TypeError:  # env does not take width/height: resize instead
            env = gymnasium.make(env_id, **make_kwargs)
    else:
        env = gymnasium.make(env_id, **make_kwargs)
    env_steps = env.spec.max_episode_steps or DEFAULT_MAX_EPISODE_STEPS
    base = wrap_gym(
        env,
        obs_type=obs_type,
        action_repeat=action_repeat,
        image_size=image_size,
        record_pixels=record_pixels,
        device=device,
    )
    return base, math.ceil(env_steps / action_repeat)
