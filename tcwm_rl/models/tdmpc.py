"""Builds TD-MPC2's latent world model at a named size."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

from tensordict.nn import TensorDictModule

from tcwm_rl.models.world_model import LatentWorldModel
from tcwm_rl.modules import (
    ConvEncoder,
    LatentActionMLP,
    QEnsemble,
    SimNorm,
    StateEncoder,
    TanhGaussianPolicy,
    TwoHot,
    zero_last_layer_,
)


@dataclass(frozen=True)
class TDMPCModelSize:
    """Widths of a TD-MPC2 model (``configs/tdmpc/model/*.yaml`` hold the named sizes)."""

    latent_dim: int
    enc_dim: int
    mlp_dim: int
    num_enc_layers: int = 2
    num_q: int = 5
    num_bins: int = 101
    vmin: float = -10.0
    vmax: float = 10.0
    simnorm_group: int = 8
    q_dropout: float = 0.01
    num_channels: int = 32
    log_std_min: float = -10.0
    log_std_max: float = 2.0


def make_tdmpc_world_model(
    obs_key: str,
    obs_shape: Sequence[int],
    action_dim: int,
    size: TDMPCModelSize,
) -> LatentWorldModel:
    """TD-MPC2 world model for a state vector (``obs_key="observation"``, shape ``[D]``) or
    stacked uint8 frames (``obs_key="pixels"``, shape ``[C, H, W]``).

    Keys: encoder ``obs_key -> latent``; dynamics ``latent, action -> ("next", "latent")``;
    reward ``-> reward_logits``; value ``-> q_logits``; policy ``latent -> action, ...``.
    """
    if len(obs_shape) == 1:
        encoder_net = StateEncoder(
            obs_shape[0],
            size.latent_dim,
            [size.enc_dim] * max(size.num_enc_layers - 1, 1),
            size.simnorm_group,
        )
    elif len(obs_shape) == 3:
        encoder_net = ConvEncoder(
            obs_shape[0],
            size.latent_dim,
            image_size=obs_shape[-1],
            channels=size.num_channels,
            simnorm_group=size.simnorm_group,
        )
    else:
        raise ValueError(
            f"make_tdmpc_world_model: observation '{obs_key}' has shape {tuple(obs_shape)}; "
            "expected [obs_dim] (state) or [C, H, W] (pixels)."
        )
    hidden = [size.mlp_dim, size.mlp_dim]
    latent_action = ["latent", "action"]
    return LatentWorldModel(
        encoder=TensorDictModule(encoder_net, in_keys=[obs_key], out_keys=["latent"]),
        dynamics=TensorDictModule(
            LatentActionMLP(
                size.latent_dim, action_dim, hidden, size.latent_dim, SimNorm(size.simnorm_group)
            ),
            in_keys=latent_action,
            out_keys=[("next", "latent")],
        ),
        reward=TensorDictModule(
            zero_last_layer_(LatentActionMLP(size.latent_dim, action_dim, hidden, size.num_bins)),
            in_keys=latent_action,
            out_keys=["reward_logits"],
        ),
        value=TensorDictModule(
            QEnsemble(
                size.latent_dim, action_dim, hidden, size.num_q, size.num_bins, size.q_dropout
            ),
            in_keys=latent_action,
            out_keys=["q_logits"],
        ),
        policy=TensorDictModule(
            TanhGaussianPolicy(
                size.latent_dim, action_dim, hidden, size.log_std_min, size.log_std_max
            ),
            in_keys=["latent"],
            out_keys=["action", "action_mean", "log_std", "log_prob"],
        ),
        two_hot=TwoHot(size.num_bins, size.vmin, size.vmax),
    )
