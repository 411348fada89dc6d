"""DINOv2 ViT-S/14 as a frozen encoder, built here (blocks: ``tcwm_rl.modules.vision.ViTBlock``)
from a local ``dinov2_vits14_pretrain.pth``: grid = the patch tokens after the final norm,
pooled = the CLS token; default 224 px."""

from __future__ import annotations

from pathlib import Path

import torch
from torch import nn
from torch.nn import functional as F

from tcwm_rl.modules.frozen.base import (
    FrozenEncoder,
    load_checked,
    read_state_dict,
    require_weights_file,
)
from tcwm_rl.modules.vision import ViTBlock

# ImageNet normalisation in pixel units (frames are 0..255).
IMAGENET_MEAN = tuple(255.0 * m for m in (0.485, 0.456, 0.406))
IMAGENET_STD = tuple(255.0 * s for s in (0.229, 0.224, 0.225))
DINOV2_INPUT_SIZE = 224
DINOV2_PATCH_SIZE = 14
DINOV2_FILE = "dinov2_vits14_pretrain.pth"


class _PatchEmbed(nn.Module):
    def __init__(self, patch_size: int, dim: int) -> None:
        super().__init__()
        self.proj = nn.Conv2d(3, dim, patch_size, stride=patch_size)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.proj(x).flatten(2).transpose(1, 2)


class DINOv2ViT(nn.Module):
    """DINOv2's ViT (ViT-S/14 by default, no registers).

    Module names are as in the official checkpoints. ImageNet-normalised ``[N, 3, H, W]``
    (``H, W`` multiples of the patch) -> tokens after the final norm
    ``[N, 1 + (H / 14) * (W / 14), dim]`` (CLS first).

    The learned positional embedding is for ``pretrain_size`` px (37 x 37 patches) and is
    interpolated bicubically to other sizes with DINOv2's 0.1 scale offset.

    Args:
        patch_size: the patch size in pixels.
        dim: the width.
        depth: the number of ``ViTBlock``s.
        num_heads: the number of attention heads.
        pretrain_size: the side in pixels the positional embedding is for.
    """

    def __init__(
        self,
        patch_size: int = DINOV2_PATCH_SIZE,
        dim: int = 384,
        depth: int = 12,
        num_heads: int = 6,
        pretrain_size: int = 518,
    ) -> None:
        super().__init__()
        self.patch_size, self.pretrain_grid = patch_size, pretrain_size // patch_size
        self.patch_embed = _PatchEmbed(patch_size, dim)
        self.cls_token = nn.Parameter(torch.zeros(1, 1, dim))
        self.pos_embed = nn.Parameter(torch.zeros(1, 1 + self.pretrain_grid**2, dim))
        self.blocks = nn.ModuleList(
            ViTBlock(dim, num_heads, layer_scale=1e-5, eps=1e-6) for _ in range(depth)
        )
        self.norm = nn.LayerNorm(dim, eps=1e-6)

    def _pos_embed(self, h: int, w: int) -> torch.Tensor:
        side = self.pretrain_grid
        if (h, w) == (side, side):
            return self.pos_embed
        grid = self.pos_embed[:, 1:].reshape(1, side, side, -1).permute(0, 3, 1, 2)
        scale = ((h + 0.1) / side, (w + 0.1) / side)
        grid = F.interpolate(grid, scale_factor=scale, mode="bicubic", antialias=False)
        return torch.cat([self.pos_embed[:, :1], grid.flatten(2).transpose(1, 2)], dim=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h, w = x.shape[-2] // self.patch_size, x.shape[-1] // self.patch_size
        tokens = self.patch_embed(x)
        tokens = torch.cat([self.cls_token.expand(len(x), -1, -1), tokens], dim=1)
        tokens = tokens + self._pos_embed(h, w)
        for block in self.blocks:
            tokens = block(tokens)
        return self.norm(tokens)


class _Tokens(nn.Module):
    """A ViT's tokens ``[N, 1 + P, D]`` -> the CLS token ``[N, D]`` or the patches ``[N, P, D]``."""

    def __init__(self, vit: nn.Module, output: str) -> None:
        super().__init__()
        self.vit, self.output = vit, output

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        tokens = self.vit(x)
        return tokens[:, 0] if self.output == "pooled" else tokens[:, 1:]


def make_dinov2_encoder(
    output: str = "pooled",
    input_size: int = DINOV2_INPUT_SIZE,
    weights_path: Path | None = None,
) -> FrozenEncoder:
    """DINOv2 ViT-S/14 as a ``FrozenEncoder``.

    Args:
        output: ``"pooled"``: CLS, ``"grid"``: patch tokens.
        input_size: the side in px (a multiple of 14).
        weights_path: the weights file (``DINOV2_FILE``).

    Returns:
        The frozen encoder.

    Raises:
        ValueError: if ``input_size`` is not a multiple of 14, or the file does not hold the
            weights.
        FileNotFoundError: if ``weights_path`` is None or not a file.
    """
    vit = DINOv2ViT()
    if input_size % vit.patch_size:
        raise ValueError(
            f"dinov2_vits14: input_size ({input_size}) must be a multiple of {vit.patch_size}."
        )
    path = require_weights_file(
        weights_path,
        f"the DINOv2 ViT-S/14 weights {DINOV2_FILE} (~85 MB, from the DINOv2 release)",
    )
    state = read_state_dict(path, DINOV2_FILE)
    state.pop("mask_token", None)  # used only by DINOv2's masked-image training
    load_checked(vit, state, path)
    side = input_size // vit.patch_size
    dim = vit.norm.normalized_shape[0]
    return FrozenEncoder(
        _Tokens(vit, output),
        backend="dinov2_vits14",
        output=output,
        input_size=input_size,
        out_shape=(dim,) if output == "pooled" else (side * side, dim),
        mean=IMAGENET_MEAN,
        std=IMAGENET_STD,
        grid_hw=(side, side),
        weights_path=path,
        feature_stride=vit.patch_size,
    )
