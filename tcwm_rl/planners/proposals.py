"""Candidate proposals of ``LatentMPC``: how a search iteration draws action sequences around
its current mean and std. A proposal is an ``nn.Module`` called as
``proposal(mean [B, T, A], std [B, T, A], num, schedule) -> [B, num, T, A]``; give your own
to ``LatentMPC(proposal=...)`` or name it in a recipe's config (``proposal._target_``)."""

from __future__ import annotations

import torch
from torch import nn


class GaussianProposal(nn.Module):
    """Candidates ``mean + std * noise``, the noise standard normal.

    The noise is drawn in the layout of the planner each schedule follows, so one seed gives
    that planner's candidates: ``"mppi"`` time-major as TD-MPC2's ``_plan``, ``"cem"``
    batch-major as stable-worldmodel's ``CEMSolver`` (both tested against them).
    """

    def forward(
        self, mean: torch.Tensor, std: torch.Tensor, num: int, schedule: str
    ) -> torch.Tensor:
        batch, horizon, action_dim = mean.shape
        if schedule == "mppi":
            noise = torch.randn(horizon, batch, num, action_dim, device=mean.device)
            noise = noise.permute(1, 2, 0, 3)
        else:
            noise = torch.randn(batch, num, horizon, action_dim, device=mean.device)
        return mean.unsqueeze(1) + std.unsqueeze(1) * noise
