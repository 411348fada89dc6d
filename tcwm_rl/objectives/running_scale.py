"""Running scale of Q values (TD-MPC2 normalises the policy objective by it)."""

from __future__ import annotations

import torch
from torch import nn


class RunningScale(nn.Module):
    """Exponential moving average (rate ``tau``) of the 5-95 percentile range of a batch.

    Floored at 1. ``update(x)`` folds a batch in; ``forward(x)`` returns ``x / scale``.

    Args:
        tau: the rate of the moving average.
    """

    def __init__(self, tau: float = 0.01) -> None:
        super().__init__()
        self.tau = tau
        self.register_buffer("value", torch.ones(()))

    @torch.no_grad()
    def update(self, x: torch.Tensor) -> None:
        q = torch.quantile(x.detach().float().flatten(), x.new_tensor([0.05, 0.95]).float())
        self.value.lerp_((q[1] - q[0]).clamp_min(1.0).to(self.value.dtype), self.tau)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x / self.value
