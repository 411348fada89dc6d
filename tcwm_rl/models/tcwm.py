"""Builds TC-WM's world model: a frozen visual encoder, the task-centric linear projection,
LeWM's action-conditioned transformer over a history window, a linear embedding decoder and
a proprio head."""

from __future__ import annotations

from dataclasses import dataclass

from tensordict.nn import TensorDictModule
from torch import nn

from tcwm_rl.models.lewm import make_window_predictor
from tcwm_rl.models.world_model import LatentWorldModel
from tcwm_rl.modules import mlp
from tcwm_rl.modules.projection import LinearDecoder, TaskCentricProjection, TCWMEncoder


@dataclass(frozen=True)
class TCWMModelSize:
    """Widths of a TC-WM model. Defaults are the paper's (latent 256 of which 64 aligned,
    proprio embedding 64, predictor depth 6 x 16 heads, MLP 2048, history 3); CPU scale is
    e.g. ``latent_dim=32, aligned_dim=8, predictor_depth=2, predictor_heads=4``.

    ``projection``: ``"linear"`` (TC-WM), ``"random"`` or ``"mlp"`` (ablations).
    ``predictor_dim``: the predictor's width between blocks; None: ``latent_dim``.
    ``predictor_projector_dim``: LeWM's MLP head after the predictor; None: a Linear.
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


def make_tcwm_world_model(
    frozen: nn.Module, embed_dim: int, proprio_dim: int, action_dim: int, size: TCWMModelSize
) -> LatentWorldModel:
    """TC-WM world model over uint8 ``pixels [..., 3, H, W]`` and ``proprio [..., P]``.

    ``frozen`` maps pixels to an embedding of ``embed_dim`` features (a patch grid
    ``[..., N, C]`` counts as ``N * C``). Keys: encoder ``pixels, proprio -> latent``;
    dynamics ``latent, action -> ("next", "latent")`` on windows (``history``) of
    ``[..., h, Z]`` and ``[..., h, action_dim]``; decoder ``latent -> embedding_reconstruction``
    ``[..., embed_dim]``; proprio_head ``latent -> proprio_prediction [..., proprio_dim]``.
    """
    projection = TaskCentricProjection(
        embed_dim,
        proprio_dim,
        size.latent_dim,
        aligned_dim=size.aligned_dim,
        proprio_embed_dim=size.proprio_embed_dim,
        kind=size.projection,
    )
    predictor = make_window_predictor(action_dim, size)
    return LatentWorldModel(
        encoder=TensorDictModule(
            TCWMEncoder(frozen, projection), in_keys=["pixels", "proprio"], out_keys=["latent"]
        ),
        dynamics=TensorDictModule(
            predictor, in_keys=["latent", "action"], out_keys=[("next", "latent")]
        ),
        decoder=TensorDictModule(
            LinearDecoder(size.latent_dim, embed_dim),
            in_keys=["latent"],
            out_keys=["embedding_reconstruction"],
        ),
        proprio_head=TensorDictModule(
            mlp(size.latent_dim, [size.proprio_head_dim], proprio_dim),
            in_keys=["latent"],
            out_keys=["proprio_prediction"],
        ),
        history=size.history,
    )
