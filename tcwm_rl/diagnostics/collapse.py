"""Embedding-collapse measures (the effective rank, which JEPALoss reports too, is in
``tcwm_rl.objectives.statistics``)."""

from __future__ import annotations

import torch


def latent_spread(embeddings: torch.Tensor) -> torch.Tensor:
    """Mean over dims of the std across the embeddings.

    How much the embedding moves from input to input (0 when every input maps to one point,
    whatever its rank).

    Args:
        embeddings: the embeddings ``[N, D]``.

    Returns:
        The mean over dims of the std across the ``N`` rows (a scalar tensor).

    Raises:
        ValueError: if ``embeddings`` is not ``[N >= 2, D]``.
    """
    if embeddings.dim() != 2 or embeddings.shape[0] < 2:
        raise ValueError(f"latent_spread: expected [N >= 2, D], got {list(embeddings.shape)}.")
    return embeddings.detach().float().std(0).mean()


def linear_probe_r2(
    features: torch.Tensor, targets: torch.Tensor, train_fraction: float = 0.8, ridge: float = 1e-3
) -> float:
    """R^2 on held-out rows of a ridge regression from features to targets.

    Fits on the first ``train_fraction`` of the rows, scores on the rest.

    Args:
        features: the features ``[N, D]``.
        targets: the targets ``[N]`` or ``[N, K]``.
        train_fraction: the share of the rows (the first ones) to fit on.
        ridge: the ridge regularisation weight.

    Returns:
        The held-out R^2 (1: the targets are a linear read-out of the features; <= 0: no better
        than their mean).

    Raises:
        ValueError: if ``features`` is not ``[N, D]`` with the targets' ``N``, or if
            ``train_fraction`` leaves fewer than 2 rows to fit or to score.
    """
    if features.dim() != 2 or targets.shape[0] != features.shape[0]:
        raise ValueError(
            f"linear_probe_r2: features [N, D] and targets [N, ...] with the same N, got "
            f"{list(features.shape)} and {list(targets.shape)}."
        )
    n_fit = int(train_fraction * len(features))
    if not 2 <= n_fit <= len(features) - 2:
        raise ValueError(
            f"linear_probe_r2: train_fraction={train_fraction} leaves {n_fit} of "
            f"{len(features)} rows to fit; both parts need at least 2."
        )
    x = features.detach().double()
    x = torch.cat([x, torch.ones(len(x), 1, dtype=x.dtype)], dim=-1)
    y = targets.detach().double().reshape(len(x), -1)
    fit, test = slice(0, n_fit), slice(n_fit, None)
    gram = x[fit].T @ x[fit] + ridge * torch.eye(x.shape[1], dtype=x.dtype)
    weight = torch.linalg.solve(gram, x[fit].T @ y[fit])
    residual = ((x[test] @ weight - y[test]) ** 2).sum(0)
    total = ((y[test] - y[test].mean(0)) ** 2).sum(0).clamp_min(1e-12)
    return float((1 - residual / total).mean())
