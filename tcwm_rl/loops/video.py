"""The env of evaluation videos: frames at a size a person can watch, whatever size the
policy observes."""

from __future__ import annotations

from typing import Any

import torch
import torch.nn.functional as F
from tensordict import TensorDictBase
from torchrl.data import Composite, Unbounded
from torchrl.envs import EnvBase, Transform

from tcwm_rl.envs import make_env

# The key of a video frame beside a pixel observation of another size (uint8 [3, H, W]).
VIDEO_KEY = "video_pixels"


class VideoFrame(Transform):
    """Keeps a video-size frame and shrinks ``pixels`` to the policy's size.

    For a pixel env rendered at the video size: keeps the newest frame of ``pixels``
    (uint8 ``[3 * frames, H, W]``) as ``video_pixels`` (uint8 ``[3, H, W]``) and gives the
    policy ``pixels`` shrunk to ``size`` x ``size`` (the mean of each block of pixels, to
    the nearest uint8; H and W multiples of ``size`` average whole blocks).
    Reads and writes ``pixels`` after reset and step; writes ``video_pixels``.

    Args:
        size: the side of the policy's ``pixels``, in pixels.
    """

    def __init__(self, size: int) -> None:
        super().__init__(in_keys=["pixels"], out_keys=["pixels"])
        self.size = size

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        pixels = next_tensordict.get("pixels")
        next_tensordict.set(VIDEO_KEY, pixels[..., -3:, :, :].clone())
        next_tensordict.set("pixels", self._shrink(pixels))
        return next_tensordict

    def _reset(
        self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase
    ) -> TensorDictBase:
        return self._call(tensordict_reset)

    def _shrink(self, pixels: torch.Tensor) -> torch.Tensor:
        lead = pixels.shape[:-3]
        flat = pixels.reshape(-1, *pixels.shape[-3:]).float()
        small = F.interpolate(flat, size=(self.size, self.size), mode="area")
        return small.round_().clamp_(0, 255).to(torch.uint8).reshape(*lead, *small.shape[1:])

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        pixels = observation_spec["pixels"]
        *lead, channels, height, width = pixels.shape

        def frames(shape: tuple[int, ...]) -> Unbounded:
            return Unbounded(shape=shape, dtype=torch.uint8, device=pixels.device)

        observation_spec[VIDEO_KEY] = frames((*lead, 3, height, width))
        observation_spec["pixels"] = frames((*lead, channels, self.size, self.size))
        return observation_spec


def make_video_env(
    name: str,
    *,
    obs_type: str,
    image_size: int,
    video_size: int,
    seed: int,
    **env_kwargs: Any,
) -> EnvBase:
    """``make_env(name, ...)`` for videos of ``video_size`` x ``video_size`` frames.

    ``obs_type="state"``: the env's ``record_pixels`` frame (``pixels``, its own camera that
    keeps the body in view). ``obs_type="pixels"``: the observation's camera rendered at
    ``video_size``, the frame kept as ``video_pixels`` and the observation shrunk to
    ``image_size`` for the policy (:class:`VideoFrame`). The policy then sees a block
    average of the large frame where training rendered at ``image_size`` directly: at 64 px
    from 256 px about 2 / 255 per pixel apart on average (dm_control cartpole and walker,
    Meta-World reach; 1-3% of the pixels, on edges, more than 16 / 255), in the video
    episodes only.

    Args:
        name: the env's name, as ``make_env`` takes it.
        obs_type: ``state`` or ``pixels``, the policy's observation.
        image_size: the side of the policy's pixel observation.
        video_size: the side of the video frames.
        seed: the env's seed.
        env_kwargs: further ``make_env`` arguments (``action_repeat``, ``frame_stack``, ...).

    Returns:
        The env.
    """
    if obs_type == "state":
        return make_env(
            name,
            obs_type="state",
            image_size=image_size,
            record_pixels=True,
            video_size=video_size,
            seed=seed,
            **env_kwargs,
        )
    env = make_env(name, obs_type=obs_type, image_size=video_size, seed=seed, **env_kwargs)
    return env if video_size == image_size else env.append_transform(VideoFrame(image_size))
