"""Where a latent slice acts: change it and measure how the decoded embedding changes."""

from __future__ import annotations

import torch

from tcwm_rl.models.world_model import LatentWorldModel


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
    frame's latent is replaced by that of a donor frame: ``[B, grid]`` (the L2 norm of the
    change of each patch). ``donors[i]`` is frame ``i``'s donor (default: the batch rolled
    by one), so the perturbation stays on the data's own latent values.

    Reads ``pixels [B, 3, H, W]`` and ``proprio [B, P]``; needs a world model whose
    ``decoder`` maps the latent back to a patch-grid embedding of ``grid`` patches (TC-WM
    with ``frozen.output=grid``)."""
    if world_model.decoder is None:
        raise ValueError("reconstruction_sensitivity needs a world model with a decoder.")
    decoder = world_model.decoder.module
    z = world_model.encode_obs(pixels, proprio)
    donors = torch.roll(torch.arange(len(z)), 1) if donors is None else donors
    swapped = z.clone()
    swapped[:, latent_slice] = z[donors, latent_slice]
    base = decoder(z).reshape(len(z), grid, -1)
    return (decoder(swapped).reshape(len(z), grid, -1) - base).norm(dim=-1)
