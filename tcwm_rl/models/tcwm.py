"""Builds TC-WM's world model: a frozen visual encoder, the task-centric linear projection,
LeWM's action-conditioned transformer over a history window, a linear embedding decoder and
a proprio head."""

from __future__ import annotations

from dataclasses import dataclass

from torch import nn

from tcwm_rl.models.lewm import PredictorLayout, window_predictor
from tcwm_rl.models.parts import as_part, check_part_names
from tcwm_rl.models.world_model import LatentWorldModel
from tcwm_rl.modules import mlp
from tcwm_rl.modules.projection import LinearDecoder, TaskCentricProjection, TCWMEncoder


@dataclass(frozen=True)
class TCWMModelSize(PredictorLayout):
    """Widths of a TC-WM model.

    Defaults are the paper's (latent 256 of which 64 aligned, proprio embedding 64, predictor
    depth 6 x 16 heads, MLP 2048, history 3); CPU scale is e.g. ``latent_dim=32,
    aligned_dim=8, predictor_depth=2, predictor_heads=4``.

    ``projection``: ``"linear"`` (TC-WM), ``"random"`` or ``"mlp"`` (ablations).
    ``predictor_dim``: the predictor's width between blocks; None: ``latent_dim``.
    ``predictor_projector_dim``: LeWM's MLP head after the predictor; None: a Linear. The
    predictor's wiring options are ``PredictorLayout``'s.
    """

    latent_dim: int = 256
    aligned_dim: int = 64
    proprio_embed_dim: int = 64
    projection: str = "linear"
    predictor_depth: int = 6
    predictor_heads: int = 16
    predictor_head_dim: int = 64
    predictor_mlp_dim: int = 2048
    predictor_dim: int | None = None
    predictor_projector_dim: int | None = None
    proprio_head_dim: int = 256
    history: int = 3


def tcwm_projection(embed_dim: int, proprio_dim: int, size: TCWMModelSize) -> nn.Module:
    """TC-WM's projection of [frozen embedding ; proprio embedding] to the latent.

    Args:
        embed_dim: the frozen embedding's size.
        proprio_dim: the proprio size.
        size: the model's widths (``size.projection``: linear, or the random / mlp ablations).

    Returns:
        The projection.
    """
    return TaskCentricProjection(
        embed_dim,
        proprio_dim,
        size.latent_dim,
        aligned_dim=size.aligned_dim,
        proprio_embed_dim=size.proprio_embed_dim,
        kind=size.projection,
    )


def tcwm_decoder(embed_dim: int, size: TCWMModelSize) -> nn.Module:
    """latent -> the frozen embedding, linearly.

    Args:
        embed_dim: the frozen embedding's size.
        size: the model's widths.

    Returns:
        The decoder.
    """
    return LinearDecoder(size.latent_dim, embed_dim)


def tcwm_proprio_head(proprio_dim: int, size: TCWMModelSize) -> nn.Module:
    """latent -> proprio, an MLP of one hidden layer.

    Args:
        proprio_dim: the proprio size.
        size: the model's widths.

    Returns:
        The proprio head.
    """
    return mlp(size.latent_dim, [size.proprio_head_dim], proprio_dim)


# The TensorDict keys of each part; the projection sits inside the encoder (TCWMEncoder).
TCWM_PARTS = {
    "projection": (["pixels", "proprio"], ["latent"]),
    "predictor": (["latent", "action"], [("next", "latent")]),
    "decoder": (["latent"], ["embedding_reconstruction"]),
    "proprio_head": (["latent"], ["proprio_prediction"]),
}


def make_tcwm_world_model(
    frozen: nn.Module,
    embed_dim: int,
    proprio_dim: int,
    action_dim: int,
    size: TCWMModelSize,
    **parts: nn.Module,
) -> LatentWorldModel:
    """TC-WM world model over uint8 ``pixels [..., 3, H, W]`` and ``proprio [..., P]``.

    Keys: encoder ``pixels, proprio -> latent``;
    dynamics ``latent, action -> ("next", "latent")`` on windows (``history``) of
    ``[..., h, Z]`` and ``[..., h, action_dim]``; decoder ``latent -> embedding_reconstruction``
    ``[..., embed_dim]``; proprio_head ``latent -> proprio_prediction [..., proprio_dim]``.

    Args:
        frozen: maps pixels to an embedding of ``embed_dim`` features (a patch grid
            ``[..., N, C]`` counts as ``N * C``).
        embed_dim: the frozen embedding's number of features.
        proprio_dim: the proprio size ``P``.
        action_dim: the action size.
        size: the model's widths.
        parts: replacements for ``projection`` (a ``TaskCentricProjection``-like module:
            ``(embedding [..., embed_dim], proprio [..., P]) -> latent``, with ``aligned_dim``),
            ``predictor``, ``decoder`` or ``proprio_head``.

    Returns:
        The world model.

    Raises:
        TypeError: if a part's name is unknown or a part is not a module.
    """
    check_part_names(parts, TCWM_PARTS, "make_tcwm_world_model")
    defaults = {
        "projection": lambda: tcwm_projection(embed_dim, proprio_dim, size),
        "predictor": lambda: window_predictor(action_dim, size),
        "decoder": lambda: tcwm_decoder(embed_dim, size),
        "proprio_head": lambda: tcwm_proprio_head(proprio_dim, size),
    }
    built = {name: parts[name] if name in parts else make() for name, make in defaults.items()}
    encoder = TCWMEncoder(frozen, built["projection"])
    return LatentWorldModel(
        encoder=as_part("encoder", encoder, *TCWM_PARTS["projection"]),
        dynamics=as_part("predictor", built["predictor"], *TCWM_PARTS["predictor"]),
        decoder=as_part("decoder", built["decoder"], *TCWM_PARTS["decoder"]),
        proprio_head=as_part("proprio_head", built["proprio_head"], *TCWM_PARTS["proprio_head"]),
        history=size.history,
    )
