"""TD-MPC2's policy prior: a max-entropy tanh-Gaussian over actions in [-1, 1]."""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import nn

from tcwm_rl.modules.mlp import mlp

_HALF_LOG_2PI = 0.5 * math.log(2 * math.pi)


class TanhGaussianPolicy(nn.Module):
    """Latent ``[..., Z]`` -> ``(action, mean, log_std, log_prob, gaussian_log_prob)``.

    ``action`` and ``mean`` are squashed by tanh into [-1, 1]; ``log_std`` is bounded to
    ``[log_std_min, log_std_max]``; ``log_prob`` ``[..., 1]`` includes the tanh correction,
    ``gaussian_log_prob`` ``[..., 1]`` is the log-density of the sample before the tanh (what
    TD-MPC2's scaled entropy reads, ``world_model.py: pi``). The one draw is
    ``randn_like(mean)``, as in the reference, so a seed gives its numbers. With
    ``deterministic=True`` the action is the squashed mean. ``action_mask`` ``[..., A]`` (0/1,
    a multi-task model's unused action dims 0) multiplies the mean, ``log_std`` and the draw
    before the rest, as the reference's multi-task ``pi`` does: masked dims act 0 and add the
    density of a unit Gaussian at 0 to the log-probabilities.

    Args:
        latent_dim: Z, the latent width.
        action_dim: the action width.
        hidden: the hidden layer widths of the MLP.
        log_std_min: the lower bound of ``log_std``.
        log_std_max: the upper bound of ``log_std``.
    """

    def __init__(
        self,
        latent_dim: int,
        action_dim: int,
        hidden: Sequence[int],
        log_std_min: float = -10.0,
        log_std_max: float = 2.0,
    ) -> None:
        super().__init__()
        self.net = mlp(latent_dim, hidden, 2 * action_dim)
        self.log_std_min, self.log_std_max = log_std_min, log_std_max
        self.action_dim = action_dim

    def forward(
        self,
        latent: torch.Tensor,
        deterministic: bool = False,
        action_mask: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        mean, raw_log_std = self.net(latent).chunk(2, dim=-1)
        log_std = self.log_std_min + 0.5 * (self.log_std_max - self.log_std_min) * (
            torch.tanh(raw_log_std) + 1
        )
        eps = torch.zeros_like(mean) if deterministic else torch.randn_like(mean)
        if action_mask is not None:
            mean, log_std, eps = mean * action_mask, log_std * action_mask, eps * action_mask
        pre_tanh = mean + eps * log_std.exp()
        gaussian_log_prob = (-0.5 * eps.pow(2) - log_std - _HALF_LOG_2PI).sum(-1, keepdim=True)
        action = torch.tanh(pre_tanh)
        correction = torch.log(torch.relu(1 - action.pow(2)) + 1e-6).sum(-1, keepdim=True)
        return action, torch.tanh(mean), log_std, gaussian_log_prob - correction, gaussian_log_prob
