"""Observation encoders: an MLP for state vectors and a conv net for stacked 64x64 frames."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn
from torch.nn import functional as F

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
    offset per image, with bilinear sampling. Identity in eval mode. Input ``[N, C, H, W]``."""

    def __init__(self, pad: int = 4) -> None:
        super().__init__()
        self.pad = pad

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not self.training or self.pad == 0:
            return x
        n, _, h, w = x.shape
        if h != w:
            raise ValueError(f"RandomShift expects square images, got {h}x{w}.")
        x = F.pad(x, (self.pad,) * 4, mode="replicate")
        eps = 1.0 / (h + 2 * self.pad)
        arange = torch.linspace(-1.0 + eps, 1.0 - eps, h + 2 * self.pad, device=x.device)[:h]
        base = torch.stack(torch.meshgrid(arange, arange, indexing="xy"), dim=-1)
        shift = torch.randint(0, 2 * self.pad + 1, (n, 1, 1, 2), device=x.device) * (2 * eps)
        return F.grid_sample(
            x, base.unsqueeze(0) + shift, padding_mode="zeros", align_corners=False
        )


class ConvEncoder(nn.Module):
    """Stacked uint8 frames ``[..., C, 64, 64]`` -> SimNorm latent ``[..., latent_dim]``.

    TD-MPC2's pixel encoder (4 convs, 32 channels) with random-shift augmentation during
    training; the frames are converted to float here, never in the replay buffer.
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
            nn.ReLU(),
            nn.Conv2d(channels, channels, 5, stride=2),
            nn.ReLU(),
            nn.Conv2d(channels, channels, 3, stride=2),
            nn.ReLU(),
            nn.Conv2d(channels, channels, 3, stride=1),
            nn.Flatten(),
        )
        with torch.no_grad():
            conv_dim = self.convs(torch.zeros(1, in_channels, image_size, image_size)).shape[-1]
        self.project = nn.Identity() if conv_dim == latent_dim else nn.Linear(conv_dim, latent_dim)
        self.simnorm = SimNorm(simnorm_group)
        self.in_channels, self.image_size = in_channels, image_size

    def forward(self, pixels: torch.Tensor) -> torch.Tensor:
        if pixels.shape[-3:] != (self.in_channels, self.image_size, self.image_size):
            raise ValueError(
                f"ConvEncoder expects pixels [..., {self.in_channels}, {self.image_size}, "
                f"{self.image_size}], got {tuple(pixels.shape)}."
            )
        lead = pixels.shape[:-3]
        x = pixels.reshape(-1, *pixels.shape[-3:]).float().div(255.0)
        x = self.augment(x) - 0.5
        z = self.simnorm(self.project(self.convs(x)))
        return z.reshape(*lead, -1)
