"""Where a latent slice acts: perturb it and measure how the decoded embedding changes."""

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
    scale: float = 1.0,
    samples: int = 16,
) -> torch.Tensor:
    """Change of the decoded frozen embedding per patch when ``latent_slice`` of the latent
    is perturbed: ``[B, grid]`` (mean over ``samples`` Gaussian perturbations of
    ``scale`` x the slice's std over the batch, the L2 norm of the change of each patch).

    Reads ``pixels [B, 3, H, W]`` and ``proprio [B, P]``; needs a world model whose
    ``decoder`` maps the latent back to a patch-grid embedding of ``grid`` patches (TC-WM
    with ``frozen.output=grid``)."""
    if world_model.decoder is None:
        raise ValueError("reconstruction_sensitivity needs a world model with a decoder.")
    decoder = world_model.decoder.module
    z = world_model.encode_obs(pixels, proprio)
    base = decoder(z).reshape(len(z), grid, -1)
    std = z[:, latent_slice].std(0, keepdim=True)
    change = torch.zeros(len(z), grid)
    for _ in range(samples):
        perturbed = z.clone()
        perturbed[:, latent_slice] += scale * std * torch.randn_like(perturbed[:, latent_slice])
        change += (decoder(perturbed).reshape(len(z), grid, -1) - base).norm(dim=-1)
    return change / samples
