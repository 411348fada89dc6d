"""TD-MPC's TOLD networks (Hansen et al. 2022; nicklashansen/tdmpc ``src/algorithm/helper.py``):
ELU MLPs, the pixel encoder, the pair of Q-functions with a LayerNorm -> tanh first layer, the
deterministic tanh policy with clipped Gaussian noise, and orthogonal initialisation."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

from tcwm_rl.modules.encoders import RandomShift


def elu_mlp(in_features: int, hidden: Sequence[int], out_features: int) -> nn.Sequential:
    """Linear -> ELU per hidden width, then a plain Linear output (TOLD's ``mlp`` and ``enc``).

    Args:
        in_features: the input width.
        hidden: the hidden layer widths.
        out_features: the output width.

    Returns:
        The MLP as an ``nn.Sequential`` (layer indices as the reference's, so its state dict
        keys map one to one).
    """
    layers: list[nn.Module] = []
    dims = [in_features, *hidden]
    for d_in, d_out in zip(dims[:-1], dims[1:], strict=False):
        layers += [nn.Linear(d_in, d_out), nn.ELU()]
    layers.append(nn.Linear(dims[-1], out_features))
    return nn.Sequential(*layers)


class UnitPixels(nn.Module):
    """Frames in [0, 255] (uint8 or float) -> float32 in [0, 1] (``helper.py: NormalizeImg``)."""

    def forward(self, pixels: torch.Tensor) -> torch.Tensor:
        return pixels.to(torch.float32).div(255.0)


class TOLDPixelEncoder(nn.Module):
    """TOLD's pixel encoder (``helper.py: enc``, ``modality: pixels``).

    ``forward(pixels [..., C, H, W]) -> latent [..., Z]``, the frames uint8 (or float in
    [0, 255]), converted here. ``net`` is the reference's ``nn.Sequential`` index for index, so
    its ``_encoder.<i>.*`` keys are ``net.<i>.*``: 0 x / 255, 1 Conv2d(C, ch, 7, s2), 3
    Conv2d(ch, ch, 5, s2), 5 and 7 Conv2d(ch, ch, 3, s2), a ReLU after each (2, 4, 6, 8),
    9 Flatten, 10 Linear(conv_dim, Z); no norm on the latent. Before ``net``, ``augment`` is
    TD-MPC's ``RandomShiftsAug`` (``RandomShift``, the same crops; pad ``int(img_size / 21)``,
    4 at 84 px): with ``shift_in_eval=False`` (the reference) it shifts in training mode only,
    so in updates (the loss's ``train()``) and never when planning (the planner's ``eval()``).

    Args:
        in_channels: C (3 x stacked frames).
        latent_dim: Z, the latent width.
        image_size: H = W of the frames (the reference's ``img_size``).
        channels: the convs' channels (``num_channels``).
        shift_pad: the random shift's pad (0: none).
        shift_in_eval: shift in eval mode too.

    Raises:
        ValueError: if ``image_size`` is below the 39 px the convs need.
    """

    def __init__(
        self,
        in_channels: int,
        latent_dim: int,
        image_size: int = 84,
        channels: int = 32,
        shift_pad: int = 4,
        shift_in_eval: bool = False,
    ) -> None:
        super().__init__()
        self.augment = RandomShift(shift_pad, in_eval=shift_in_eval)
        layers: list[nn.Module] = [UnitPixels()]
        for i, kernel in enumerate((7, 5, 3, 3)):
            layers += [nn.Conv2d(channels if i else in_channels, channels, kernel, 2), nn.ReLU()]
        side = image_size
        for kernel in (7, 5, 3, 3):  # each conv's output side, no padding
            side = (side - kernel) // 2 + 1
        if side < 1:
            raise ValueError(
                f"TOLDPixelEncoder: image_size={image_size} leaves nothing after its four "
                "stride-2 convs; give image_size >= 39 (the reference's: 84)."
            )
        conv_dim = channels * side * side
        self.net = nn.Sequential(*layers, nn.Flatten(), nn.Linear(conv_dim, latent_dim))
        self.in_channels, self.image_size, self.conv_dim = in_channels, image_size, conv_dim

    def forward(self, pixels: torch.Tensor) -> torch.Tensor:
        if pixels.shape[-3:] != (self.in_channels, self.image_size, self.image_size):
            raise ValueError(
                f"TOLDPixelEncoder expects pixels [..., {self.in_channels}, {self.image_size}, "
                f"{self.image_size}], got {tuple(pixels.shape)}."
            )
        lead = pixels.shape[:-3]
        x = self.augment(pixels.reshape(-1, *pixels.shape[-3:]))
        return self.net(x).reshape(*lead, -1)


def orthogonal_init_(module: nn.Module) -> nn.Module:
    """TOLD's init (``helper.py: orthogonal_init``): orthogonal weights, zero biases.

    Linear layers get gain 1, convs the ReLU gain; LayerNorms keep ones and zeros.

    Args:
        module: the module to initialise in place.

    Returns:
        ``module``.
    """
    for layer in module.modules():
        if isinstance(layer, nn.Linear | nn.Conv2d):
            gain = nn.init.calculate_gain("relu") if isinstance(layer, nn.Conv2d) else 1.0
            nn.init.orthogonal_(layer.weight, gain)
            if layer.bias is not None:
                nn.init.zeros_(layer.bias)
    return module


class LatentActionNet(nn.Module):
    """``net([latent ; action])``: TOLD's dynamics and reward (``TOLD.next``).

    Args:
        net: maps ``[..., Z + A]`` to the output.
    """

    def __init__(self, net: nn.Module) -> None:
        super().__init__()
        self.net = net

    def forward(self, latent: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat([latent, action], dim=-1))


def told_q_net(latent_dim: int, action_dim: int, mlp_dim: int) -> nn.Sequential:
    """One TOLD Q-function (``helper.py: q``): Linear -> LayerNorm -> tanh, Linear -> ELU,
    Linear to one value."""
    return nn.Sequential(
        nn.Linear(latent_dim + action_dim, mlp_dim),
        nn.LayerNorm(mlp_dim),
        nn.Tanh(),
        nn.Linear(mlp_dim, mlp_dim),
        nn.ELU(),
        nn.Linear(mlp_dim, 1),
    )


class TOLDQPair(nn.Module):
    """TOLD's two Q-functions on ``[latent ; action]`` (``TOLD.Q``).

    ``forward(latent [..., Z], action [..., A]) -> [..., 2, 1]``: both values, the member dim
    before the value as ``QEnsemble``'s logits, so losses and planners read it the same way
    (``reduce_q`` of two members takes both). Each head's last layer starts at zero.

    Args:
        latent_dim: Z, the latent width.
        action_dim: A, the action width.
        mlp_dim: the hidden width.
    """

    num_q = 2

    def __init__(self, latent_dim: int, action_dim: int, mlp_dim: int) -> None:
        super().__init__()
        self.q1 = told_q_net(latent_dim, action_dim, mlp_dim)
        self.q2 = told_q_net(latent_dim, action_dim, mlp_dim)

    def forward(self, latent: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        x = torch.cat([latent, action], dim=-1)
        return torch.stack([self.q1(x), self.q2(x)], dim=-2)


class TOLDPolicy(nn.Module):
    """TOLD's policy (``TOLD.pi``): ``tanh(mlp(z))`` plus clipped Gaussian noise.

    ``forward(latent [..., Z], deterministic=False, action_mask=None) -> (action, mean)``;
    ``action_mask`` ``[..., A]`` (a multi-task model's, 0 on a task's unused dims) zeroes those
    dims of the mean and of the noisy action. With noise the action is
    ``mean + clamp(noise_std * eps, -noise_clip, noise_clip)`` (``eps`` standard normal, one
    ``normal_`` draw as the reference's ``TruncatedNormal.sample``), clamped into
    ``[-1 + 1e-6, 1 - 1e-6]`` with a straight-through gradient (the clamp passes gradients as
    the identity). The reference acts, plans and trains with ``noise_std = min_std`` (0.05).

    Args:
        latent_dim: Z, the latent width.
        action_dim: the action width.
        hidden: the hidden layer widths.
        noise_std: the noise's standard deviation (0: the mean).
        noise_clip: the bound of the noise.

    Raises:
        ValueError: if ``noise_std`` or ``noise_clip`` is negative.
    """

    def __init__(
        self,
        latent_dim: int,
        action_dim: int,
        hidden: Sequence[int],
        noise_std: float = 0.05,
        noise_clip: float = 0.3,
    ) -> None:
        super().__init__()
        if noise_std < 0 or noise_clip < 0:
            raise ValueError(
                f"TOLDPolicy: noise_std and noise_clip must be >= 0, got {noise_std}, {noise_clip}."
            )
        self.net = elu_mlp(latent_dim, hidden, action_dim)
        self.noise_std, self.noise_clip = float(noise_std), float(noise_clip)

    def forward(
        self,
        latent: torch.Tensor,
        deterministic: bool = False,
        action_mask: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        mean = torch.tanh(self.net(latent))
        if action_mask is not None:  # a multi-task model's unused action dims act 0
            mean = mean * action_mask
        if deterministic or self.noise_std == 0:
            return mean, mean
        eps = torch.empty_like(mean).normal_() * self.noise_std
        x = mean + eps.clamp(-self.noise_clip, self.noise_clip)
        if action_mask is not None:
            x = x * action_mask
        clamped = x.clamp(-1 + 1e-6, 1 - 1e-6)
        return x - x.detach() + clamped.detach(), mean

    def extra_repr(self) -> str:
        return f"noise_std={self.noise_std}, noise_clip={self.noise_clip}"
