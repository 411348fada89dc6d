"""A Q-function ensemble whose members run as one batched matmul per layer."""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import nn
from torch.nn import functional as F

from tcwm_rl.modules.mlp import Mish, SparseDropout


class EnsembleLinear(nn.Module):
    """``num_members`` independent linear maps held as one ``[E, in, out]`` weight.

    Input ``[E, N, in]`` (or ``[N, in]``, shared by all members) -> ``[E, N, out]``;
    ``members`` (indices) runs only those members, ``E`` then being their number.

    Args:
        num_members: the number of members.
        in_features: the input width.
        out_features: the output width.
    """

    def __init__(self, num_members: int, in_features: int, out_features: int) -> None:
        super().__init__()
        self.weight = nn.Parameter(torch.empty(num_members, in_features, out_features))
        self.bias = nn.Parameter(torch.empty(num_members, 1, out_features))
        bound = 1.0 / math.sqrt(in_features)
        for i in range(num_members):  # the same init as nn.Linear, member by member
            nn.init.kaiming_uniform_(self.weight.data[i].T, a=math.sqrt(5))
        nn.init.uniform_(self.bias, -bound, bound)

    def forward(self, x: torch.Tensor, members: torch.Tensor | None = None) -> torch.Tensor:
        weight, bias = _select(self.weight, members), _select(self.bias, members)
        if x.dim() == 2:
            return torch.baddbmm(bias, x.expand(weight.shape[0], *x.shape), weight)
        return torch.baddbmm(bias, x, weight)


class EnsembleLayerNorm(nn.Module):
    """LayerNorm with a separate affine per member.

    Input ``[E, N, features]`` (``E`` the number of ``members`` when they are given).

    Args:
        num_members: the number of members.
        features: the normalised width.
    """

    def __init__(self, num_members: int, features: int) -> None:
        super().__init__()
        self.weight = nn.Parameter(torch.ones(num_members, 1, features))
        self.bias = nn.Parameter(torch.zeros(num_members, 1, features))

    def forward(self, x: torch.Tensor, members: torch.Tensor | None = None) -> torch.Tensor:
        # unit affine inside layer_norm: torch 2.13's CPU kernel without one is ~2x slower
        unit = x.new_ones(x.shape[-1])
        normed = F.layer_norm(x, x.shape[-1:], unit, torch.zeros_like(unit))
        return torch.addcmul(_select(self.bias, members), normed, _select(self.weight, members))


def _select(param: torch.Tensor, members: torch.Tensor | None) -> torch.Tensor:
    return param if members is None else param.index_select(0, members)


class QEnsemble(nn.Module):
    """TD-MPC2's ensemble of distributional Q-functions on ``[latent ; action]``.

    Members: Linear -> Dropout -> LN -> Mish, (Linear -> LN -> Mish) x (depth - 1), Linear to
    ``num_bins`` logits (zero-initialised). ``forward(latent [..., Z], action [..., A])``
    returns logits ``[..., num_q, num_bins]`` (the ensemble dim before the bins, as in
    torchrl's ``TdMpc2QEnsemble``). Replaces that class because it runs the members through
    ``vmap`` over functional calls; stacked weights with one ``baddbmm`` per layer are faster
    on CPU (benchmarks/throughput.py) and give the same numbers as per-member evaluation.
    ``members`` (indices, e.g. ``draw_pair()``) evaluates only those members: TD-MPC2's
    min/avg targets read two drawn members, so the other ``num_q - 2`` need not run.

    Args:
        latent_dim: Z, the latent width.
        action_dim: A, the action width.
        hidden: the hidden layer widths (at least one).
        num_q: the number of members (>= 2: two are drawn for targets).
        num_bins: the number of logits per member.
        dropout: the dropout after the first Linear (0: none).

    Raises:
        ValueError: if ``num_q`` < 2 or ``hidden`` is empty.
    """

    def __init__(
        self,
        latent_dim: int,
        action_dim: int,
        hidden: Sequence[int],
        num_q: int = 5,
        num_bins: int = 101,
        dropout: float = 0.01,
    ) -> None:
        super().__init__()
        if num_q < 2:
            raise ValueError(
                f"QEnsemble needs num_q >= 2 (two are drawn for targets), got {num_q}."
            )
        if not hidden:
            raise ValueError("QEnsemble needs at least one hidden layer.")
        dims = [latent_dim + action_dim, *hidden]
        layers: list[nn.Module] = []
        for i, (d_in, d_out) in enumerate(zip(dims[:-1], dims[1:], strict=False)):
            layers.append(EnsembleLinear(num_q, d_in, d_out))
            if i == 0 and dropout > 0:
                layers.append(SparseDropout(dropout))
            layers += [EnsembleLayerNorm(num_q, d_out), Mish()]
        head = EnsembleLinear(num_q, dims[-1], num_bins)
        nn.init.zeros_(head.weight)
        nn.init.zeros_(head.bias)
        self.net = nn.Sequential(*layers, head)
        self.num_q, self.num_bins = num_q, num_bins

    def forward(
        self, latent: torch.Tensor, action: torch.Tensor, members: torch.Tensor | None = None
    ) -> torch.Tensor:
        x = torch.cat([latent, action], dim=-1)
        lead = x.shape[:-1]
        x = x.reshape(-1, x.shape[-1])
        for layer in self.net:
            if isinstance(layer, EnsembleLinear | EnsembleLayerNorm):
                x = layer(x, members)
            else:
                x = layer(x)
        return x.transpose(0, 1).reshape(*lead, x.shape[0], self.num_bins)  # [..., E, bins]

    def draw_pair(self, device: torch.device | str | None = None) -> torch.Tensor | None:
        """Indices of two members drawn at random, or ``None`` (all) when ``num_q == 2``.

        The ``randperm`` is drawn either way, as the reference's ``WorldModel.Q`` does, so
        the random stream after it is the reference's.

        Args:
            device: the device of the drawn indices.

        Returns:
            The indices of two members, or ``None`` (all) when ``num_q == 2``.
        """
        pair = torch.randperm(self.num_q, device=device)[:2]
        return None if self.num_q == 2 else pair

    def member(self, index: int) -> nn.Sequential:
        """Member ``index`` as a plain ``nn.Sequential`` of ``nn.Linear``/``nn.LayerNorm``.

        The copy shares no storage with the ensemble (used to check the batched evaluation).

        Args:
            index: the member's index.

        Returns:
            The member as an ``nn.Sequential``.
        """
        modules: list[nn.Module] = []
        for layer in self.net:
            if isinstance(layer, EnsembleLinear):
                lin = nn.Linear(layer.weight.shape[1], layer.weight.shape[2])
                lin.weight.data.copy_(layer.weight.data[index].T)
                lin.bias.data.copy_(layer.bias.data[index, 0])
                modules.append(lin)
            elif isinstance(layer, EnsembleLayerNorm):
                ln = nn.LayerNorm(layer.weight.shape[-1])
                ln.weight.data.copy_(layer.weight.data[index, 0])
                ln.bias.data.copy_(layer.bias.data[index, 0])
                modules.append(ln)
            else:
                modules.append(layer)
        return nn.Sequential(*modules)


def pair_logits(q_net: nn.Module, latent: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
    """Logits ``[..., 2, bins]`` of two members drawn at random.

    When ``q_net`` is a ``QEnsemble`` only the two drawn members run; any other Q module
    gives all its members (``reduce_q`` then draws the two).

    Args:
        q_net: the Q module.
        latent: the latent ``[..., Z]``.
        action: the action ``[..., A]``.

    Returns:
        The logits ``[..., 2, bins]`` (a ``QEnsemble``) or of all members (any other Q module).
    """
    if isinstance(q_net, QEnsemble):
        return q_net(latent, action, q_net.draw_pair(latent.device))
    return q_net(latent, action)


class DynamicsEnsemble(nn.Module):
    """``K`` dynamics modules of one layout as one (``model.dynamics_ensemble=K``).

    ``forward(*inputs)`` (any dynamics' signature: ``(latent, action)``, or windows of them)
    gives the members' mean prediction when evaluating and planning; in training mode each
    sample (the inputs' first dim) takes the prediction of a member drawn for it at this
    call, so each member learns from its own random share of every batch and the members stay
    apart where the data does not pin them down: their disagreement (``members``) is the
    epistemic signal (``diagnostics.disagreement_calibration``).

    Args:
        members: the member modules (two or more, one layout, each its own initialisation).

    Raises:
        ValueError: for fewer than two members.
    """

    def __init__(self, members: list[nn.Module]) -> None:
        super().__init__()
        if len(members) < 2:
            raise ValueError(f"DynamicsEnsemble needs two or more members, got {len(members)}.")
        self.members_ = nn.ModuleList(members)

    def members(self, *inputs: torch.Tensor) -> torch.Tensor:
        """Every member's prediction, stacked ``[K, ...]``."""
        return torch.stack([member(*inputs) for member in self.members_])

    def forward(self, *inputs: torch.Tensor) -> torch.Tensor:
        predictions = self.members(*inputs)
        if not self.training:
            return predictions.mean(0)
        batch = predictions.shape[1]
        pick = torch.randint(len(self.members_), (batch,), device=predictions.device)
        return predictions[pick, torch.arange(batch, device=predictions.device)]
