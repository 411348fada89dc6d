"""SIGReg: Sketched Isotropic Gaussian Regularisation (LeJEPA, LeWorldModel)."""

from __future__ import annotations

import math

import torch
from torch import distributed as dist
from torch import nn
from torch.distributed import _functional_collectives as funcol


def _world_size() -> int:
    if dist.is_available() and dist.is_initialized():
        return dist.get_world_size()
    return 1


def _check_int(name: str, value: int, minimum: int) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise ValueError(f"SIGReg {name} must be an integer >= {minimum}, got {value!r}.")


class SIGReg(nn.Module):
    r"""Sliced Epps-Pulley statistic of embeddings against :math:`\mathcal N(0, 1)`.

    For embeddings :math:`x_1..x_N \in \mathbb R^D`, ``num_projections`` (:math:`M`) unit
    directions :math:`a_m` drawn fresh each call, and knots :math:`t_k = k\,\Delta`,
    :math:`\Delta = t_{max}/(K-1)`, :math:`k = 0..K-1`:

    .. math::

        \hat\varphi_m(t) = \frac1N \sum_{n=1}^N e^{\,i t\, a_m^\top x_n}, \qquad
        \mathrm{SIGReg}(x) = \frac1M \sum_{m=1}^M N \sum_{k=0}^{K-1} w_k
            \big|\hat\varphi_m(t_k) - e^{-t_k^2/2}\big|^2,

        w_k = c_k\, \Delta\, e^{-t_k^2/2}, \qquad c_0 = c_{K-1} = 1,\ c_k = 2 \text{ otherwise}.

    :math:`|\cdot|^2 = (\overline{\cos} - e^{-t^2/2})^2 + \overline{\sin}^2`. The sum is the
    trapezoid rule for the Epps-Pulley integral
    :math:`N \int_{-t_{max}}^{t_{max}} |\hat\varphi - \varphi|^2 e^{-t^2/2}\,dt` folded onto
    :math:`[0, t_{max}]` (the integrand is even, hence :math:`c_k` is twice the usual
    trapezoid weight). This is LeWM's ``module.SIGReg`` (and LeJEPA's ``MINIMAL.md``) exactly,
    including the factor :math:`N`. Under the null hypothesis its expectation is
    :math:`\sum_k w_k (1 - e^{-t_k^2}) \approx 1.05` for the defaults, whatever :math:`N`.

    ``forward`` reads ``[N, D]`` or ``[N, T, D]`` (``N`` the batch the statistic is taken
    over; with ``T`` it is computed per time step and averaged over ``T``) and returns a
    scalar. Under ``torch.distributed`` with several processes, every rank uses rank 0's
    directions and the characteristic-function sums and counts of all ranks are summed
    (autograd-aware), so the statistic is that of the global batch; its all-reduce backward
    sums the ranks' gradients, which DDP's gradient averaging turns back into the gradient of
    the global statistic.

    Args:
        num_projections: the number :math:`M` of unit directions (an integer >= 1).
        num_knots: the number :math:`K` of knots (an integer >= 2).
        t_max: the last knot :math:`t_{max}` (a finite number > 0).

    Raises:
        ValueError: if an argument is out of range.
    """

    def __init__(self, num_projections: int = 1024, num_knots: int = 17, t_max: float = 3.0):
        super().__init__()
        _check_int("num_projections", num_projections, 1)
        _check_int("num_knots", num_knots, 2)
        if not (isinstance(t_max, int | float) and math.isfinite(t_max) and t_max > 0):
            raise ValueError(f"SIGReg t_max must be a finite number > 0, got {t_max!r}.")
        self.num_projections = num_projections
        self.t_max = float(t_max)
        knots = torch.linspace(0.0, self.t_max, num_knots)
        trapezoid = torch.full((num_knots,), 2 * self.t_max / (num_knots - 1))
        trapezoid[[0, -1]] /= 2
        target = torch.exp(-knots.square() / 2)
        self.register_buffer("knots", knots, persistent=False)
        self.register_buffer("target", target, persistent=False)
        self.register_buffer("weights", trapezoid * target, persistent=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """The statistic of a batch of embeddings.

        Args:
            x: embeddings ``[N, D]`` or ``[N, T, D]``.

        Returns:
            The scalar statistic.

        Raises:
            ValueError: if ``x`` is neither ``[N, D]`` nor ``[N, T, D]`` with ``N >= 2``.
        """
        if x.dim() not in (2, 3) or x.shape[0] < 2:
            raise ValueError(
                "SIGReg expects embeddings of shape [N, D] or [N, T, D] with a batch N >= 2 "
                f"(the statistic is taken over dim 0), got shape {tuple(x.shape)}."
            )
        if x.dim() == 2:
            x = x.unsqueeze(1)
        # Directions, knots and phases in float32 at least (float64 stays float64): a bf16 or
        # fp16 input (e.g. under autocast) is projected in its own dtype, as LeWM's
        # ``proj @ A`` is under autocast, but the phases are not rounded again to it.
        work = torch.promote_types(x.dtype, torch.float32)
        directions = torch.randn(x.shape[-1], self.num_projections, device=x.device, dtype=work)
        directions = directions / directions.norm(dim=0)
        distributed = _world_size() > 1
        if distributed:
            dist.broadcast(directions, src=0)
        knots, target, weights = (b.to(work) for b in (self.knots, self.target, self.weights))
        projected = (x @ directions.to(x.dtype)).to(work)  # [N, T, M]
        phase = projected.unsqueeze(-1) * knots  # [N, T, M, K]
        sums = torch.stack((phase.cos().sum(0), phase.sin().sum(0)))  # [2, T, M, K]
        count = torch.tensor(x.shape[0], device=x.device, dtype=work)
        if distributed:
            sums = funcol.all_reduce(sums, "sum", dist.group.WORLD)  # autograd: sums the grads
            dist.all_reduce(count)
        ecf = sums / count
        error = (ecf[0] - target).square() + ecf[1].square()  # [T, M, K]
        return (error @ weights).mean() * count

    def extra_repr(self) -> str:
        return (
            f"num_projections={self.num_projections}, num_knots={self.knots.numel()}, "
            f"t_max={self.t_max}"
        )
