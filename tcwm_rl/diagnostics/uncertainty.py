"""Whether a dynamics ensemble's disagreement (``model.dynamics_ensemble=K``) is calibrated:
does it rise where the model's one-step prediction is actually wrong, on real trajectories."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from tcwm_rl.diagnostics.rollouts import check_trajectories, rank_correlation
from tcwm_rl.models.world_model import LatentWorldModel
from tcwm_rl.modules.ensemble import DynamicsEnsemble


@dataclass(frozen=True)
class Calibration:
    """The ensemble's disagreement against its mean prediction's error, step by step.

    Attributes:
        spearman: rank correlation of disagreement and error over the steps: 1 the
            disagreement orders the steps as their errors do, ~0 it says nothing.
        pearson: their linear correlation.
        bins: ``(mean disagreement, mean error)`` per quantile bin of disagreement, lowest
            first: a calibrated ensemble's errors rise bin by bin (the reliability plot).
        steps: the steps measured.
    """

    spearman: float
    pearson: float
    bins: list[tuple[float, float]]
    steps: int


@torch.no_grad()
def disagreement_calibration(
    world_model: LatentWorldModel, latents: torch.Tensor, actions: torch.Tensor, bins: int = 5
) -> Calibration:
    """Each step's member disagreement (the variance across members, summed over the latent)
    against the squared error of the members' mean to the encoded real next latent.

    Args:
        world_model: a model whose dynamics is a ``DynamicsEnsemble``.
        latents: the encoded trajectories ``[N, T, Z]`` (held-out, or shifted data).
        actions: their actions ``[N, T, A]``.
        bins: the quantile bins of the reliability plot.

    Returns:
        The correlations and the bins.

    Raises:
        ValueError: if the dynamics is no ensemble, or for shapes that do not fit.
    """
    ensemble = world_model.dynamics.module
    if not isinstance(ensemble, DynamicsEnsemble):
        raise ValueError(
            "disagreement_calibration: the world model's dynamics is not a DynamicsEnsemble; "
            "train it with model.dynamics_ensemble=K (K >= 2)."
        )
    history = world_model.history
    check_trajectories(latents, actions, history + 1)
    n, t_len = latents.shape[:2]
    cols = torch.arange(history - 1, t_len - 1).repeat(n)
    rows = torch.arange(n).repeat_interleave(t_len - history)
    if history == 1:
        predictions = ensemble.members(latents[rows, cols], actions[rows, cols])  # [K, S, Z]
    else:
        window = cols[:, None] + torch.arange(-(history - 1), 1)
        inputs = latents[rows[:, None], window], actions[rows[:, None], window]
        predictions = ensemble.members(*inputs)[..., -1, :]
    disagreement = predictions.float().var(0).sum(-1)  # [S]
    error = (predictions.float().mean(0) - latents[rows, cols + 1].float()).pow(2).sum(-1)
    pearson = float(torch.corrcoef(torch.stack([disagreement, error]))[0, 1])
    order = disagreement.argsort()
    chunks = [
        (float(disagreement[part].mean()), float(error[part].mean()))
        for part in order.tensor_split(min(bins, len(order)))
    ]
    return Calibration(float(rank_correlation(disagreement, error)), pearson, chunks, len(rows))
