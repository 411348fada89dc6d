"""TD-MPC's TOLD networks (Hansen et al. 2022; nicklashansen/tdmpc ``src/algorithm/helper.py``):
ELU MLPs, the pair of Q-functions with a LayerNorm -> tanh first layer, the deterministic tanh
policy with clipped Gaussian noise, and orthogonal initialisation."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn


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

    ``forward(latent [..., Z], deterministic=False) -> (action, mean)``. With noise the action is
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
        self, latent: torch.Tensor, deterministic: bool = False
    ) -> tuple[torch.Tensor, torch.Tensor]:
        mean = torch.tanh(self.net(latent))
        if deterministic or self.noise_std == 0:
            return mean, mean
        eps = torch.empty_like(mean).normal_() * self.noise_std
        x = mean + eps.clamp(-self.noise_clip, self.noise_clip)
        clamped = x.clamp(-1 + 1e-6, 1 - 1e-6)
        return x - x.detach() + clamped.detach(), mean

    def extra_repr(self) -> str:
        return f"noise_std={self.noise_std}, noise_clip={self.noise_clip}"
