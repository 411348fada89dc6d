"""Builds LeWorldModel's JEPA world model: an image encoder with a BatchNorm projector and an
action-conditioned causal transformer predictor over a history window."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

from tensordict.nn import TensorDictModule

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
    """Widths of a LeWM model (``configs/lewm/model/*.yaml`` hold the named sizes).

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


def make_lewm_world_model(action_dim: int, size: LeWMModelSize) -> LatentWorldModel:
    """LeWM world model over uint8 ``pixels`` ``[..., 3, H, W]``.

    Keys: encoder ``pixels -> latent``; dynamics ``latent, action -> ("next", "latent")``
    on windows (``history = size.history``): latents ``[..., h, Z]`` and action blocks
    ``[..., h, action_dim]`` -> predictions ``[..., h, Z]``.
    """
    if size.encoder == "conv":
        backbone = SmallConvNet(size.image_size, size.conv_channels, size.backbone_dim)
    elif size.encoder == "vit":
        backbone = ViT(
            size.image_size, size.vit_patch, size.backbone_dim, size.vit_depth, size.vit_heads
        )
    else:
        raise ValueError(f"LeWM encoder must be one of {ENCODERS}, got {size.encoder!r}.")
    encoder = ImageEncoder(
        backbone, Projector(backbone.out_dim, size.projector_dim, size.latent_dim), size.image_size
    )
    predictor = make_window_predictor(action_dim, size)
    return LatentWorldModel(
        encoder=TensorDictModule(encoder, in_keys=["pixels"], out_keys=["latent"]),
        dynamics=TensorDictModule(
            predictor, in_keys=["latent", "action"], out_keys=[("next", "latent")]
        ),
        history=size.history,
    )
