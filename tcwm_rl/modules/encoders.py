"""Observation encoders: an MLP for state vectors and a conv net for stacked 64x64 frames."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

from tcwm_rl.modules.mlp import SimNorm, mlp


class StateEncoder(nn.Module):
    """State vector ``[..., obs_dim]`` -> SimNorm latent ``[..., latent_dim]``."""

    def __init__(
        self, obs_dim: int, latent_dim: int, hidden: Sequence[int], simnorm_group: int = 8
    ) -> None:
        super().__init__()
        self.net = mlp(obs_dim, hidden, latent_dim, out_activation=SimNorm(simnorm_group))

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        return self.net(observation)


class RandomShift(nn.Module):
    """DrQ random-shift augmentation: pad by ``pad`` (replicate) and crop back at a random
    integer offset per image. Identity in eval mode. Input ``[N, C, H, W]`` of any dtype
    (uint8 frames shift before they become floats).

    DrQ and TD-MPC2 crop with ``grid_sample`` at pixel centres, which gives these values;
    one gather of each image's pixels at clamped indices (the replicate padding) skips the
    bilinear sampling and the padded copy, several times faster on CPU."""

    def __init__(self, pad: int = 4) -> None:
        super().__init__()
        self.pad = pad

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not self.training or self.pad == 0:
            return x
        n, c, h, w = x.shape
        if h != w:
            raise ValueError(f"RandomShift expects square images, got {h}x{w}.")
        shift = torch.randint(0, 2 * self.pad + 1, (n, 2), device=x.device) - self.pad
        pixels = torch.arange(h, device=x.device)
        cols = (pixels + shift[:, :1]).clamp_(0, w - 1)  # [N, W]
        rows = (pixels + shift[:, 1:]).clamp_(0, h - 1)  # [N, H]
        index = (rows[:, :, None] * w + cols[:, None, :]).reshape(n, 1, h * w)
        return x.reshape(n, c, h * w).gather(2, index.expand(n, c, h * w)).reshape(n, c, h, w)


class ConvEncoder(nn.Module):
    """Stacked uint8 frames ``[..., C, 64, 64]`` -> SimNorm latent ``[..., latent_dim]``.

    TD-MPC2's pixel encoder (4 convs, 32 channels) with random-shift augmentation during
    training; the frames are converted to float here, never in the replay buffer. The convs
    start orthogonal with ReLU gain (TD-MPC1, DrQ-v2), not at torch's default, which shrinks
    a small object's signal through the four convs: conv features of cartpole frames differ
    by 0.002 across frames at the default and 0.05 orthogonal.
    """

    def __init__(
        self,
        in_channels: int,
        latent_dim: int,
        image_size: int = 64,
        channels: int = 32,
        shift_pad: int = 4,
        simnorm_group: int = 8,
    ) -> None:
        super().__init__()
        self.augment = RandomShift(shift_pad)
        self.convs = nn.Sequential(
            nn.Conv2d(in_channels, channels, 7, stride=2),
            nn.ReLU(inplace=True),
            nn.Conv2d(channels, channels, 5, stride=2),
            nn.ReLU(inplace=True),
            nn.Conv2d(channels, channels, 3, stride=2),
            nn.ReLU(inplace=True),
            nn.Conv2d(channels, channels, 3, stride=1),
            nn.Flatten(),
        )
        for conv in self.convs:
            if isinstance(conv, nn.Conv2d):
                nn.init.orthogonal_(conv.weight, nn.init.calculate_gain("relu"))
                nn.init.zeros_(conv.bias)
        with torch.no_grad():
            conv_dim = self.convs(torch.zeros(1, in_channels, image_size, image_size)).shape[-1]
        # Linear -> LayerNorm before SimNorm, as the state encoder ends: without the norm the
        # projection's outputs grew to ~20 during pretraining, saturating every SimNorm group
        # (latent std across frames 2e-9, effective rank 3.2; with it 8e-4 and 13.3)
        self.project = (
            nn.Identity()
            if conv_dim == latent_dim
            else nn.Sequential(nn.Linear(conv_dim, latent_dim), nn.LayerNorm(latent_dim))
        )
        self.simnorm = SimNorm(simnorm_group)
        self.in_channels, self.image_size = in_channels, image_size
        self.convs.to(memory_format=torch.channels_last)  # ~1.5x faster convs on CPU

    def forward(self, pixels: torch.Tensor) -> torch.Tensor:
        if pixels.shape[-3:] != (self.in_channels, self.image_size, self.image_size):
            raise ValueError(
                f"ConvEncoder expects pixels [..., {self.in_channels}, {self.image_size}, "
                f"{self.image_size}], got {tuple(pixels.shape)}."
            )
        lead = pixels.shape[:-3]
        z = self.simnorm(self.project(self.conv_features(pixels.reshape(-1, *pixels.shape[-3:]))))
        return z.reshape(*lead, -1)

    def conv_features(self, pixels: torch.Tensor) -> torch.Tensor:
        """Frames ``[N, C, H, W]`` (uint8 or float in [0, 255]) -> flat conv features
        ``[N, conv_dim]``, shifted in training mode; what the projection reads."""
        x = self.augment(pixels)
        x = x.to(torch.float32, memory_format=torch.channels_last, copy=True)
        return self.convs(x.div_(255.0).sub_(0.5))
