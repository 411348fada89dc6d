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
    """``latents [B, D]`` with ``part`` replaced by that of ``latents[donors]``."""
    swapped = latents.clone()
    swapped[:, part] = latents[donors, part]
    return swapped


@torch.no_grad()
def decoded_change(
    world_model: LatentWorldModel, latents: torch.Tensor, perturbed: torch.Tensor, grid: int
) -> torch.Tensor:
    """Per-patch L2 norm of ``decoder(perturbed) - decoder(latents)``: ``[B, grid]``. Needs a
    world model whose ``decoder`` maps the latent back to a patch-grid embedding of ``grid``
    patches (TC-WM with ``frozen.output=grid``)."""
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
    """Change of the decoded frozen embedding per patch when ``latent_slice`` of each
    frame's latent is replaced by that of a donor frame: ``[B, grid]``. ``donors[i]`` is
    frame ``i``'s donor (default: the batch rolled by one), so the perturbation stays on the
    data's own latent values. Reads ``pixels [B, 3, H, W]`` and ``proprio [B, P]``."""
    latents = world_model.encode_obs(pixels, proprio)
    donors = torch.roll(torch.arange(len(latents)), 1) if donors is None else donors
    return decoded_change(world_model, latents, swap_slice(latents, donors, latent_slice), grid)


@dataclass
class ContextSplit:
    """Least-squares map from the aligned slice (plus a bias) to the context slice, fitted on
    ``fit_latents [N, D]``: ``context = predicted(aligned) + residual``."""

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
        """Share of the context's variance over ``latents`` that the aligned slice predicts."""
        context = latents[:, self.context]
        residual = context - self.predicted(latents)
        return float(1 - residual.var(0).sum() / context.var(0).sum().clamp_min(1e-12))

    def swap_aligned(self, latents: torch.Tensor, donors: torch.Tensor) -> torch.Tensor:
        """The aligned slice swapped, the context moved by what the aligned slice predicts."""
        swapped = swap_slice(latents, donors, self.aligned)
        prediction = self.predicted(latents)
        swapped[:, self.context] += prediction[donors] - prediction
        return swapped

    def swap_residual(self, latents: torch.Tensor, donors: torch.Tensor) -> torch.Tensor:
        """Only the context's residual (what the aligned slice does not predict) swapped."""
        residual = latents[:, self.context] - self.predicted(latents)
        swapped = latents.clone()
        swapped[:, self.context] += residual[donors] - residual
        return swapped


def _with_bias(x: torch.Tensor) -> torch.Tensor:
    return torch.cat([x, torch.ones(len(x), 1, dtype=x.dtype, device=x.device)], dim=-1)
