"""Statistics of a batch of embeddings that a loss reports and the diagnostics reuse."""

from __future__ import annotations

import torch


def effective_rank(embeddings: torch.Tensor) -> torch.Tensor:
    """Effective rank (Roy & Vetterli 2007) of a batch of embeddings.

    ``exp`` of the entropy of the normalised singular values of the centred matrix. A
    diagnostic of a loss: NaN (not an error) for embeddings with a NaN or inf, or whose SVD
    does not converge, so the loss's own NaN guard names what went wrong.

    Args:
        embeddings: ``[N, D]``.

    Returns:
        The effective rank: 1 for a collapsed (rank-1 or constant) batch, up to ``min(N, D)``
        for an isotropic one; NaN for non-finite embeddings.

    Raises:
        ValueError: if ``embeddings`` is not ``[N >= 2, D]``.
    """
    if embeddings.dim() != 2 or embeddings.shape[0] < 2:
        raise ValueError(f"effective_rank: expected [N >= 2, D], got {list(embeddings.shape)}.")
    x = embeddings.detach().float()
    x = x - x.mean(0, keepdim=True)
    if not bool(torch.isfinite(x).all()):
        return x.new_tensor(float("nan"))
    try:
        s = torch.linalg.svdvals(x)
    except torch.linalg.LinAlgError:  # finite but too ill-conditioned to converge
        return x.new_tensor(float("nan"))
    if s.sum() <= 0:
        return s.new_tensor(1.0)
    p = s / s.sum()
    return torch.exp(-(p * torch.log(p.clamp_min(1e-12))).sum())
