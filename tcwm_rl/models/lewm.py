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


@dataclass(frozen=True)
class PredictorLayout:
    """How the window predictor is wired.

    Shared by ``LeWMModelSize`` and ``TCWMModelSize`` (``ActionConditionedPredictor``'s
    options). The defaults are this package's layout; LeWM's released predictor
    (``model=paper``) is ``predictor_input_proj=False, predictor_pos_std=1.0,
    predictor_block_norms=True, predictor_dropout=0.1, action_embedder="lewm"``.
    """

    predictor_input_proj: bool = True  # a Linear from the latent to the width; False: none (LeWM)
    predictor_pos_std: float = 0.02  # std of the positional embedding's init (LeWM: 1)
    predictor_block_norms: bool = False  # LeWM's LayerNorm inside attention and MLP sublayers
    predictor_dropout: float = 0.0  # on attention weights and sublayer outputs (LeWM: 0.1)
    action_embedder: str = "mlp"  # mlp | lewm (LeWM's Conv1d-smoothed Embedder)
    action_smoothed_dim: int = 10  # lewm: the smoothing width (LeWM's default)
    action_mlp_scale: int = 4  # lewm: the embedder MLP's hidden width / the model width


class WindowPredictorSize(Protocol):
    """The predictor fields that ``LeWMModelSize`` and ``TCWMModelSize`` share.

    They include ``PredictorLayout``'s.
    """

    latent_dim: int
    predictor_depth: int
    predictor_heads: int
    predictor_head_dim: int
    predictor_mlp_dim: int
    predictor_dim: int | None
    predictor_projector_dim: int | None
    history: int
    predictor_input_proj: bool
    predictor_pos_std: float
    predictor_block_norms: bool
    predictor_dropout: float
    action_embedder: str
    action_smoothed_dim: int
    action_mlp_scale: int


def make_window_predictor(action_dim: int, size: WindowPredictorSize) -> ActionConditionedPredictor:
    """LeWM's AdaLN-zero causal transformer over windows of ``size.history`` latents.

    TC-WM uses the same one.

    Args:
        action_dim: the action size.
        size: the predictor's widths and layout.

    Returns:
        The predictor.
    """
    return ActionConditionedPredictor(
        size.latent_dim,
        action_dim,
        depth=size.predictor_depth,
        num_heads=size.predictor_heads,
        head_dim=size.predictor_head_dim,
        mlp_dim=size.predictor_mlp_dim,
        max_history=max(size.history, 1),
        dropout=size.predictor_dropout,
        model_dim=size.predictor_dim or size.latent_dim,
        projector_dim=size.predictor_projector_dim,
        input_proj=size.predictor_input_proj,
        pos_std=size.predictor_pos_std,
        block_norms=size.predictor_block_norms,
        action_embedder=size.action_embedder,
        action_smoothed_dim=size.action_smoothed_dim,
        action_mlp_scale=size.action_mlp_scale,
    )


@dataclass(frozen=True)
class LeWMModelSize(PredictorLayout):
    """Widths of a LeWM model (``tcwm_rl/configs/lewm/model/*.yaml`` hold the named sizes).

    ``encoder="conv"``: ``SmallConvNet`` (CPU scale, 64 px); ``"vit"``: a ViT (ViT-tiny at
    224 px, patch 14, in the paper; LeWM's HuggingFace ViT is ``vit_eps=1e-12,
    vit_init="hf"``). ``pixel_normalization``: ``"symmetric"`` ([-1, 1]) or ``"imagenet"``
    (LeWM's).
    """

    encoder: str = "conv"
    image_size: int = 64
    latent_dim: int = 64
    backbone_dim: int = 128
    conv_channels: int = 32
    vit_patch: int = 14
    vit_depth: int = 12
    vit_heads: int = 3
    vit_eps: float = 1e-5  # the ViT's LayerNorm epsilon (LeWM's HuggingFace ViT: 1e-12)
    vit_init: str = "default"  # default | hf (HuggingFace ViT's init, LeWM's)
    pixel_normalization: str = "symmetric"  # symmetric | imagenet (LeWM's)
    projector_dim: int = 256
    predictor_depth: int = 2
    predictor_heads: int = 4
    predictor_head_dim: int = 32
    predictor_mlp_dim: int = 256
    predictor_dim: int | None = None  # width between blocks; None: latent_dim (LeWM's layout)
    predictor_projector_dim: int | None = None  # LeWM's pred_proj MLP (2048); None: a Linear
    history: int = 3


def lewm_encoder(size: LeWMModelSize) -> nn.Module:
    """LeWM's image encoder; uint8 pixels in.

    The backbone of ``size.encoder`` (a small conv net or a ViT) and a BatchNorm projector to
    ``size.latent_dim``.

    Args:
        size: the model's widths.

    Returns:
        The image encoder.

    Raises:
        ValueError: if ``size.encoder`` is not one of ``ENCODERS``.
    """
    if size.encoder == "conv":
        backbone = SmallConvNet(size.image_size, size.conv_channels, size.backbone_dim)
    elif size.encoder == "vit":
        backbone = ViT(
            size.image_size,
            size.vit_patch,
            size.backbone_dim,
            size.vit_depth,
            size.vit_heads,
            eps=size.vit_eps,
            init=size.vit_init,
        )
    else:
        raise ValueError(f"LeWM encoder must be one of {ENCODERS}, got {size.encoder!r}.")
    projector = Projector(backbone.out_dim, size.projector_dim, size.latent_dim)
    return ImageEncoder(backbone, projector, size.image_size, size.pixel_normalization)


def window_predictor(action_dim: int, size: WindowPredictorSize) -> nn.Module:
    """The predictor part of LeWM and TC-WM (``make_window_predictor``).

    Args:
        action_dim: the action size.
        size: the predictor's widths and layout.

    Returns:
        The predictor.
    """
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
        action_dim: the action size.
        size: the model's widths.
        parts: replacements for ``encoder`` or ``predictor`` (an ``nn.Module`` taking and
            returning that part's tensors, or a TensorDictModule with its keys).

    Returns:
        The world model.

    Raises:
        TypeError: if a part's name is unknown or a part is not a module.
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
