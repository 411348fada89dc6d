"""Builds LeWorldModel's JEPA world model: an image encoder with a BatchNorm projector and an
action-conditioned causal transformer predictor over a history window."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

from torch import nn

from tcwm_rl.models.parts import as_part, check_part_names
from tcwm_rl.models.world_model import LatentWorldModel
from tcwm_rl.modules import (
    ActionConditionedPredictor,
    ImageEncoder,
    Projector,
    SmallConvNet,
    ViT,
)

ENCODERS = ("conv", "vit")


class WindowPredictorSize(Protocol):
    """The predictor fields that ``LeWMModelSize`` and ``TCWMModelSize`` share."""

    latent_dim: int
    predictor_depth: int
    predictor_heads: int
    predictor_head_dim: int
    predictor_mlp_dim: int
    predictor_dim: int | None
    predictor_projector_dim: int | None
    history: int


def make_window_predictor(action_dim: int, size: WindowPredictorSize) -> ActionConditionedPredictor:
    """LeWM's AdaLN-zero causal transformer over windows of ``size.history`` latents (TC-WM
    uses the same one)."""
    return ActionConditionedPredictor(
        size.latent_dim,
        action_dim,
        depth=size.predictor_depth,
        num_heads=size.predictor_heads,
        head_dim=size.predictor_head_dim,
        mlp_dim=size.predictor_mlp_dim,
        max_history=max(size.history, 1),
        model_dim=size.predictor_dim or size.latent_dim,
        projector_dim=size.predictor_projector_dim,
    )


@dataclass(frozen=True)
class LeWMModelSize:
    """Widths of a LeWM model (``tcwm_rl/configs/lewm/model/*.yaml`` hold the named sizes).

    ``encoder="conv"``: ``SmallConvNet`` (CPU scale, 64 px); ``"vit"``: a ViT (ViT-tiny at
    224 px, patch 14, in the paper).
    """

    encoder: str = "conv"
    image_size: int = 64
    latent_dim: int = 64
    backbone_dim: int = 128
    conv_channels: int = 32
    vit_patch: int = 14
    vit_depth: int = 12
    vit_heads: int = 3
    projector_dim: int = 256
    predictor_depth: int = 2
    predictor_heads: int = 4
    predictor_head_dim: int = 32
    predictor_mlp_dim: int = 256
    predictor_dim: int | None = None  # width between blocks; None: latent_dim (LeWM's layout)
    predictor_projector_dim: int | None = None  # LeWM's pred_proj MLP (2048); None: a Linear
    history: int = 3


def lewm_encoder(size: LeWMModelSize) -> nn.Module:
    """LeWM's image encoder: the backbone of ``size.encoder`` (a small conv net or a ViT) and
    a BatchNorm projector to ``size.latent_dim``; uint8 pixels in."""
    if size.encoder == "conv":
        backbone = SmallConvNet(size.image_size, size.conv_channels, size.backbone_dim)
    elif size.encoder == "vit":
        backbone = ViT(
            size.image_size, size.vit_patch, size.backbone_dim, size.vit_depth, size.vit_heads
        )
    else:
        raise ValueError(f"LeWM encoder must be one of {ENCODERS}, got {size.encoder!r}.")
    projector = Projector(backbone.out_dim, size.projector_dim, size.latent_dim)
    return ImageEncoder(backbone, projector, size.image_size)


def window_predictor(action_dim: int, size: WindowPredictorSize) -> nn.Module:
    """The predictor part of LeWM and TC-WM (``make_window_predictor``)."""
    return make_window_predictor(action_dim, size)


# The TensorDict keys of each part (the predictor works on windows [..., h, *]).
LEWM_PARTS = {
    "encoder": (["pixels"], ["latent"]),
    "predictor": (["latent", "action"], [("next", "latent")]),
}


def make_lewm_world_model(
    action_dim: int, size: LeWMModelSize, **parts: nn.Module
) -> LatentWorldModel:
    """LeWM world model over uint8 ``pixels`` ``[..., 3, H, W]``.

    Keys: encoder ``pixels -> latent``; dynamics ``latent, action -> ("next", "latent")``
    on windows (``history = size.history``): latents ``[..., h, Z]`` and action blocks
    ``[..., h, action_dim]`` -> predictions ``[..., h, Z]``.

    Args:
        parts: replacements for ``encoder`` or ``predictor`` (an ``nn.Module`` taking and
            returning that part's tensors, or a TensorDictModule with its keys).
    """
    check_part_names(parts, LEWM_PARTS, "make_lewm_world_model")
    defaults = {
        "encoder": lambda: lewm_encoder(size),
        "predictor": lambda: window_predictor(action_dim, size),
    }
    built = {name: parts[name] if name in parts else make() for name, make in defaults.items()}
    return LatentWorldModel(
        encoder=as_part("encoder", built["encoder"], *LEWM_PARTS["encoder"]),
        dynamics=as_part("predictor", built["predictor"], *LEWM_PARTS["predictor"]),
        history=size.history,
    )
