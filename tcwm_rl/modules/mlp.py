"""MLP building blocks of TD-MPC2: Linear -> LayerNorm -> Mish, and SimNorm."""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import nn
from torch.nn import functional as F


class _GroupSoftmax(torch.autograd.Function):
    """Softmax over the last dim of ``[..., groups, size]`` with a hand-written backward:
    torch 2.13's CPU softmax over an 8-wide last dim is ~2.5x slower forward and ~2x slower
    forward + backward than these few whole-tensor ops (benchmarks/throughput.py, SimNorm rows)."""

    @staticmethod
    def forward(ctx, x: torch.Tensor) -> torch.Tensor:
        e = (x - x.amax(-1, keepdim=True)).exp_()
        y = e.div_(e.sum(-1, keepdim=True))
        ctx.save_for_backward(y)
        return y

    @staticmethod
    def backward(ctx, grad: torch.Tensor) -> torch.Tensor:
        (y,) = ctx.saved_tensors
        gy = grad * y
        return gy.sub_(y * gy.sum(-1, keepdim=True))


class SimNorm(nn.Module):
    """Simplicial normalisation: a softmax over consecutive groups of ``group_size`` features.

    Each group sums to one, which bounds the latent and keeps TD-MPC2's dynamics stable.
    The input's last dim must be a multiple of ``group_size``.

    Args:
        group_size: the number of features per group (> 0).

    Raises:
        ValueError: if ``group_size`` is not positive.
    """

    def __init__(self, group_size: int = 8) -> None:
        super().__init__()
        if group_size <= 0:
            raise ValueError(f"SimNorm group_size must be a positive integer, got {group_size}.")
        self.group_size = group_size

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.shape[-1] % self.group_size:
            raise ValueError(
                f"SimNorm: the last dim ({x.shape[-1]}) must be a multiple of "
                f"group_size={self.group_size}."
            )
        groups = x.unflatten(-1, (-1, self.group_size))
        return _GroupSoftmax.apply(groups).flatten(-2)

    def extra_repr(self) -> str:
        return f"group_size={self.group_size}"


class SparseDropout(nn.Module):
    """``nn.Dropout`` for a small ``p`` (TD-MPC2's Q dropout is 0.01).

    On CPU it draws the dropped positions as geometric gaps (~``p * n`` random numbers
    instead of ``n``), the same i.i.d. Bernoulli(p) mask; ``bernoulli_`` over a
    [2, 768, 384] activation took longer than the layer's matmul (benchmarks/throughput.py,
    dropout rows). From p = 0.3 on (where the two cost the same on CPU) and on other devices
    it is ``F.dropout``.

    Args:
        p: the dropout probability, in [0, 1).

    Raises:
        ValueError: if ``p`` is not in [0, 1).
    """

    def __init__(self, p: float) -> None:
        super().__init__()
        if not 0.0 <= p < 1.0:
            raise ValueError(f"SparseDropout: p must be in [0, 1), got {p}.")
        self.p = p

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not self.training or self.p == 0.0:
            return x
        if x.device.type != "cpu" or self.p >= 0.3:
            return F.dropout(x, self.p, training=True)
        return (
            x.reshape(-1)
            .mul(1.0 / (1.0 - self.p))
            .index_fill_(0, dropped_positions(x.numel(), self.p), 0.0)
            .view_as(x)
        )

    def extra_repr(self) -> str:
        return f"p={self.p}"


def dropped_positions(n: int, p: float) -> torch.Tensor:
    """Indices in ``[0, n)``, each one in independently with probability ``p``.

    The gaps between successive ones are Geometric(p), drawn in float64 (exact positions up
    to 2^53).

    Args:
        n: the number of positions.
        p: the probability of each position being in.

    Returns:
        The chosen indices, as a long tensor.
    """
    mean = n * p
    draws = int(mean + 6.0 * math.sqrt(mean) + 16)
    while True:
        positions = torch.empty(draws, dtype=torch.float64).geometric_(p).cumsum_(0)
        if positions[-1] > n:  # the draws cover [1, n]; else draw again with more
            break
        draws *= 2
    return positions[positions <= n].long().sub_(1)


def _mish_without_grad(x: torch.Tensor) -> torch.Tensor:
    """Mish through ``exp`` and in-place arithmetic: ``tanh(softplus(x)) = h / (h + 1)`` with
    ``h = e^x + e^(2x) / 2`` (no cancellation at either end); two new tensors instead of three,
    and no softplus, which costs several times an exp on CPU."""
    # past the clamp the factor rounds to 1; it keeps e^(2x) finite (float16 overflows sooner)
    e = x.clamp(max=5.0 if x.dtype == torch.float16 else 20.0).exp_()
    h = torch.addcmul(e, e, e, value=0.5)
    return h.div_(torch.add(h, 1.0, out=e)).mul_(x)


class Mish(nn.Module):
    """Mish, ``x * tanh(softplus(x))``.

    Without autograd (planning, targets) it runs ``_mish_without_grad``, about 3x faster on
    CPU; with autograd the three ops, whose backward kernels beat a hand-written backward and
    torch 2.13's fused ``F.mish`` (benchmarks/throughput.py, Mish rows).
    """

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if torch.is_grad_enabled() and x.requires_grad:
            return x * torch.tanh(F.softplus(x))
        return _mish_without_grad(x)


class NormedLinear(nn.Sequential):
    """Linear -> (Dropout) -> LayerNorm -> activation (``Mish`` by default).

    Args:
        in_features: the input width.
        out_features: the output width.
        activation: the activation; None: ``Mish()``.
        dropout: the dropout after the Linear (0: none).
    """

    def __init__(
        self,
        in_features: int,
        out_features: int,
        activation: nn.Module | None = None,
        dropout: float = 0.0,
    ) -> None:
        layers: list[nn.Module] = [nn.Linear(in_features, out_features)]
        if dropout > 0:
            layers.append(SparseDropout(dropout))
        layers += [nn.LayerNorm(out_features), activation if activation is not None else Mish()]
        super().__init__(*layers)


def mlp(
    in_features: int,
    hidden: Sequence[int],
    out_features: int,
    out_activation: nn.Module | None = None,
    dropout: float = 0.0,
) -> nn.Sequential:
    """``NormedLinear`` hidden layers, then a plain ``Linear`` output layer.

    With ``out_activation`` (e.g. ``SimNorm``) the output layer is a ``NormedLinear`` one
    ending in it (as TD-MPC2's encoder and dynamics: Linear -> LayerNorm -> SimNorm).

    Args:
        in_features: the input width.
        hidden: the hidden layer widths.
        out_features: the output width.
        out_activation: the output layer's activation; None: a plain ``Linear`` output.
        dropout: the dropout of the first hidden layer only, as in TD-MPC2's Q-functions.

    Returns:
        The MLP as an ``nn.Sequential``.
    """
    layers: list[nn.Module] = []
    dims = [in_features, *hidden]
    for i, (d_in, d_out) in enumerate(zip(dims[:-1], dims[1:], strict=False)):
        layers.append(NormedLinear(d_in, d_out, dropout=dropout if i == 0 else 0.0))
    if out_activation is None:
        layers.append(nn.Linear(dims[-1], out_features))
    else:
        layers.append(NormedLinear(dims[-1], out_features, activation=out_activation))
    return nn.Sequential(*layers)


class LatentActionMLP(nn.Module):
    """``f([latent ; action])``: the shape of TD-MPC2's dynamics and reward heads.

    ``forward(latent [..., Z], action [..., A]) -> [..., out_features]``.

    Args:
        latent_dim: Z, the latent width.
        action_dim: A, the action width.
        hidden: the hidden layer widths.
        out_features: the output width.
        out_activation: the output layer's activation; None: a plain ``Linear`` output.
    """

    def __init__(
        self,
        latent_dim: int,
        action_dim: int,
        hidden: Sequence[int],
        out_features: int,
        out_activation: nn.Module | None = None,
    ) -> None:
        super().__init__()
        self.net = mlp(latent_dim + action_dim, hidden, out_features, out_activation)

    def forward(self, latent: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat([latent, action], dim=-1))
