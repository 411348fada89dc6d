"""How reward and Q heads encode scalars: symlog two-hot bins (TD-MPC2) or one plain value
(TD-MPC). Both codecs offer ``decode(head output) -> [..., 1]`` and
``loss(head output, target [..., 1]) -> [..., 1]``."""

from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F
from torchrl.modules.models.tdmpc2 import symlog_two_hot_decode
from torchrl.objectives.tdmpc2 import symlog_two_hot


class TwoHot(nn.Module):
    """Discrete regression over ``num_bins`` bins uniformly spaced in symlog space.

    The bins span ``[vmin, vmax]``; wraps TorchRL's ``symlog_two_hot`` /
    ``symlog_two_hot_decode``.

    ``encode``: scalars ``[..., 1]`` -> two-hot targets ``[..., num_bins]``;
    ``decode``: logits ``[..., num_bins]`` -> scalars ``[..., 1]``;
    ``cross_entropy`` (``loss``): logits and scalar targets -> per-element loss ``[..., 1]``.

    Args:
        num_bins: the number of bins (>= 2).
        vmin: the lower end of the bins, in symlog space.
        vmax: the upper end of the bins, in symlog space (> ``vmin``).

    Raises:
        ValueError: if ``num_bins`` < 2 or ``vmax`` <= ``vmin``.
    """

    def __init__(self, num_bins: int = 101, vmin: float = -10.0, vmax: float = 10.0) -> None:
        super().__init__()
        if num_bins < 2:
            raise ValueError(f"TwoHot num_bins must be >= 2, got {num_bins}.")
        if vmax <= vmin:
            raise ValueError(f"TwoHot needs vmin < vmax, got vmin={vmin}, vmax={vmax}.")
        self.num_bins, self.vmin, self.vmax = num_bins, float(vmin), float(vmax)

    def encode(self, value: torch.Tensor) -> torch.Tensor:
        """Scalars ``[..., 1]`` -> two-hot targets ``[..., num_bins]``.

        NaN scalars give NaN rows (so a NaN reward surfaces as a NaN loss, not an index error).

        Args:
            value: the scalars ``[..., 1]``.

        Returns:
            The two-hot targets ``[..., num_bins]``.
        """
        nan = torch.isnan(value)
        encoded = symlog_two_hot(value.masked_fill(nan, 0.0), self.vmin, self.vmax, self.num_bins)
        mask = nan if value.shape[-1:] == (1,) else nan.unsqueeze(-1)
        return encoded.masked_fill(mask, float("nan"))

    def decode(self, logits: torch.Tensor) -> torch.Tensor:
        return symlog_two_hot_decode(logits, self.vmin, self.vmax, self.num_bins)

    def cross_entropy(self, logits: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        return -(self.encode(target) * F.log_softmax(logits, dim=-1)).sum(-1, keepdim=True)

    def loss(self, logits: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        return self.cross_entropy(logits, target)

    def extra_repr(self) -> str:
        return f"num_bins={self.num_bins}, vmin={self.vmin}, vmax={self.vmax}"


class ScalarValue(nn.Module):
    """A head's one output is the scalar itself, trained by squared error (TD-MPC's reward and Q).

    ``decode``: ``[..., 1]`` -> the same; ``loss``: ``(output - target) ** 2`` ``[..., 1]``
    (the reference's ``helper.py: mse`` with ``reduction="none"``). ``num_bins`` is 0, the
    models' word for "no bins"; a head built for it has one output.
    """

    num_bins = 0

    def decode(self, output: torch.Tensor) -> torch.Tensor:
        return output

    def loss(self, output: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        return (output - target).pow(2)


def make_codec(num_bins: int, vmin: float = -10.0, vmax: float = 10.0) -> TwoHot | ScalarValue:
    """The codec of ``num_bins``: 0 a ``ScalarValue``, 2 or more a ``TwoHot``.

    Args:
        num_bins: 0 (a scalar head) or the number of two-hot bins (>= 2).
        vmin: the two-hot bins' lower end, in symlog space.
        vmax: the two-hot bins' upper end, in symlog space.

    Returns:
        The codec.

    Raises:
        ValueError: if ``num_bins`` is 1 or negative.
    """
    if num_bins == 0:
        return ScalarValue()
    if num_bins < 2:
        raise ValueError(
            f"num_bins must be 0 (scalar heads trained by squared error, TD-MPC) or >= 2 "
            f"(two-hot bins, TD-MPC2), got {num_bins}."
        )
    return TwoHot(num_bins, vmin, vmax)


def head_width(num_bins: int) -> int:
    """The outputs of a reward or Q head for ``num_bins``: the bins, or 1 for a scalar head."""
    return max(num_bins, 1)
