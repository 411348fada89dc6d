"""Where a latent slice acts: change it and measure how the decoded embedding changes.

A slice's raw swap (``swap_slice``) replaces it by a donor frame's and leaves the rest of
the latent alone. When the context slice also encodes what the aligned slice does (nothing
in TC-WM's loss forbids it), the two raw swaps partly cancel in the decoder; ``ContextSplit``
separates the context into the part linearly predicted by the aligned slice and a residual,
so that the aligned slice's swap can carry its predicted context along and the context's swap
can move its residual only.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from tcwm_rl.models.world_model import LatentWorldModel


def swap_slice(latents: torch.Tensor, donors: torch.Tensor, part: slice) -> torch.Tensor:
    """The latents with one slice replaced by the donors'.

    Args:
        latents: the latents ``[B, D]``.
        donors: the donor row of each latent (indexes ``latents``).
        part: the slice of the latent to replace.

    Returns:
        ``latents [B, D]`` with ``part`` replaced by that of ``latents[donors]``.
    """
    swapped = latents.clone()
    swapped[:, part] = latents[donors, part]
    return swapped


@torch.no_grad()
def decoded_change(
    world_model: LatentWorldModel, latents: torch.Tensor, perturbed: torch.Tensor, grid: int
) -> torch.Tensor:
    """Per-patch L2 norm of ``decoder(perturbed) - decoder(latents)``.

    Needs a world model whose ``decoder`` maps the latent back to a patch-grid embedding of
    ``grid`` patches (TC-WM with ``frozen.output=grid``).

    Args:
        world_model: the world model whose decoder decodes.
        latents: the latents ``[B, D]``.
        perturbed: the perturbed latents ``[B, D]``.
        grid: the number of patches of the decoded embedding.

    Returns:
        The per-patch change ``[B, grid]``.

    Raises:
        ValueError: if the world model has no decoder.
    """
    if world_model.decoder is None:
        raise ValueError("decoded_change needs a world model with a decoder (TC-WM).")
    decoder = world_model.decoder.module
    base = decoder(latents).reshape(len(latents), grid, -1)
    return (decoder(perturbed).reshape(len(latents), grid, -1) - base).norm(dim=-1)


@torch.no_grad()
def reconstruction_sensitivity(
    world_model: LatentWorldModel,
    pixels: torch.Tensor,
    proprio: torch.Tensor,
    latent_slice: slice,
    grid: int,
    donors: torch.Tensor | None = None,
) -> torch.Tensor:
    """Change of the decoded frozen embedding per patch under a latent-slice swap.

    ``latent_slice`` of each frame's latent is replaced by that of a donor frame, so the
    perturbation stays on the data's own latent values.

    Args:
        world_model: the world model that encodes and decodes (see ``decoded_change``).
        pixels: the frames ``[B, 3, H, W]``.
        proprio: the proprio ``[B, P]``.
        latent_slice: the slice of the latent to swap.
        grid: the number of patches of the decoded embedding.
        donors: ``donors[i]`` is frame ``i``'s donor; None: the batch rolled by one.

    Returns:
        The per-patch change ``[B, grid]``.
    """
    latents = world_model.encode_obs(pixels, proprio)
    donors = torch.roll(torch.arange(len(latents)), 1) if donors is None else donors
    return decoded_change(world_model, latents, swap_slice(latents, donors, latent_slice), grid)


@dataclass
class ContextSplit:
    """Least-squares map from the aligned slice (plus a bias) to the context slice.

    Fitted on ``fit_latents [N, D]`` (``fit``): ``context = predicted(aligned) + residual``.

    Args:
        aligned: the aligned slice of the latent.
        context: the context slice of the latent.
        weight: the map ``[aligned + 1, context]``.
    """

    aligned: slice
    context: slice
    weight: torch.Tensor  # [aligned + 1, context]

    @classmethod
    @torch.no_grad()
    def fit(cls, fit_latents: torch.Tensor, aligned: slice, context: slice) -> ContextSplit:
        inputs = _with_bias(fit_latents[:, aligned])
        weight = torch.linalg.lstsq(inputs.double(), fit_latents[:, context].double()).solution
        return cls(aligned, context, weight.to(fit_latents.dtype))

    def predicted(self, latents: torch.Tensor) -> torch.Tensor:
        return _with_bias(latents[:, self.aligned]) @ self.weight

    def explained(self, latents: torch.Tensor) -> float:
        """Share of the context's variance over ``latents`` that the aligned slice predicts.

        Args:
            latents: the latents ``[N, D]``.

        Returns:
            The explained share of the context's variance.
        """
        context = latents[:, self.context]
        residual = context - self.predicted(latents)
        return float(1 - residual.var(0).sum() / context.var(0).sum().clamp_min(1e-12))

    def swap_aligned(self, latents: torch.Tensor, donors: torch.Tensor) -> torch.Tensor:
        """The aligned slice swapped, the context moved by what the aligned slice predicts.

        Args:
            latents: the latents ``[B, D]``.
            donors: the donor row of each latent (indexes ``latents``).

        Returns:
            The perturbed latents ``[B, D]``.
        """
        swapped = swap_slice(latents, donors, self.aligned)
        prediction = self.predicted(latents)
        swapped[:, self.context] += prediction[donors] - prediction
        return swapped

    def swap_residual(self, latents: torch.Tensor, donors: torch.Tensor) -> torch.Tensor:
        """Only the context's residual (what the aligned slice does not predict) swapped.

        Args:
            latents: the latents ``[B, D]``.
            donors: the donor row of each latent (indexes ``latents``).

        Returns:
            The perturbed latents ``[B, D]``.
        """
        residual = latents[:, self.context] - self.predicted(latents)
        swapped = latents.clone()
        swapped[:, self.context] += residual[donors] - residual
        return swapped


def _with_bias(x: torch.Tensor) -> torch.Tensor:
    return torch.cat([x, torch.ones(len(x), 1, dtype=x.dtype, device=x.device)], dim=-1)
