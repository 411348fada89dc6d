"""TD-MPC's TOLD parts (nicklashansen/tdmpc ``src/algorithm/tdmpc.py: TOLD``) at the widths of a
``TDMPCModelSize``: the ``model.parts.*`` that ``method=tdmpc`` (``model=told``) names, each a
drop-in for the TD-MPC2 part of the same name (``models/tdmpc.py``).

Every part starts as the reference's: orthogonal weights and zero biases
(``helper.py: orthogonal_init``), the reward head's and both Q-nets' last layers at zero.
Reward and Q heads have one output per value with ``model.num_bins: 0`` (TOLD's scalar heads,
trained by squared error) or ``num_bins`` two-hot logits.
"""

from __future__ import annotations

from collections.abc import Sequence

from tensordict.nn import TensorDictModule
from torch import nn

from tcwm_rl.models.tdmpc import TDMPCModelSize, make_tdmpc_world_model
from tcwm_rl.models.world_model import LatentWorldModel
from tcwm_rl.modules import (
    LatentActionNet,
    TOLDPolicy,
    TOLDQPair,
    elu_mlp,
    head_width,
    orthogonal_init_,
    zero_last_layer_,
)


def told_encoder(obs_shape: Sequence[int], size: TDMPCModelSize) -> nn.Module:
    """TOLD's state encoder (``helper.py: enc``): Linear -> ELU -> Linear to the latent, no norm.

    Args:
        obs_shape: ``[obs_dim]``.
        size: the widths (``enc_dim``, ``latent_dim``).

    Returns:
        The encoder.

    Raises:
        ValueError: if ``obs_shape`` is not a state vector's.
    """
    if len(obs_shape) != 1:
        raise ValueError(
            f"told_encoder: observation shape {tuple(obs_shape)}; TOLD's encoder here takes a "
            "state vector [obs_dim] (obs=state)."
        )
    return orthogonal_init_(elu_mlp(obs_shape[0], [size.enc_dim], size.latent_dim))


def _latent_action_net(action_dim: int, size: TDMPCModelSize, out: int) -> LatentActionNet:
    net = elu_mlp(size.latent_dim + action_dim, [size.mlp_dim, size.mlp_dim], out)
    return LatentActionNet(orthogonal_init_(net))


def told_dynamics(action_dim: int, size: TDMPCModelSize) -> nn.Module:
    """(latent, action) -> next latent: TOLD's ELU MLP, no norm on the output.

    Args:
        action_dim: the action size.
        size: the widths.

    Returns:
        The dynamics.
    """
    return _latent_action_net(action_dim, size, size.latent_dim)


def told_reward(action_dim: int, size: TDMPCModelSize) -> nn.Module:
    """(latent, action) -> reward (``num_bins: 0``) or two-hot logits; last layer at zero.

    Args:
        action_dim: the action size.
        size: the widths.

    Returns:
        The reward head.
    """
    return zero_last_layer_(_latent_action_net(action_dim, size, head_width(size.num_bins)))


def told_value(action_dim: int, size: TDMPCModelSize) -> nn.Module:
    """(latent, action) -> both Q-values ``[..., 2, 1]`` (TOLD's ``_Q1``, ``_Q2``).

    Args:
        action_dim: the action size.
        size: the widths (``num_q`` must be 2, ``num_bins`` 0).

    Returns:
        The Q pair.

    Raises:
        ValueError: if ``size.num_q`` is not 2 or ``size.num_bins`` is not 0.
    """
    if size.num_q != 2 or size.num_bins != 0:
        raise ValueError(
            f"told_value: TOLD has two scalar Q-nets (model.num_q=2, model.num_bins=0), got "
            f"num_q={size.num_q}, num_bins={size.num_bins}; for an ensemble or two-hot Q use "
            "model.parts.value._target_=tcwm_rl.models.tdmpc.tdmpc_value."
        )
    q = orthogonal_init_(TOLDQPair(size.latent_dim, action_dim, size.mlp_dim))
    for head in (q.q1, q.q2):
        zero_last_layer_(head)
    return q


def told_policy(
    action_dim: int, size: TDMPCModelSize, noise_std: float = 0.05, noise_clip: float = 0.3
) -> TensorDictModule:
    """TOLD's policy ``latent -> action, action_mean`` (``TOLD.pi``).

    Args:
        action_dim: the action size.
        size: the widths.
        noise_std: the std of the noise it acts, plans and trains with (the reference's
            ``min_std``).
        noise_clip: the noise's bound (the reference's ``sample(clip=0.3)``).

    Returns:
        The policy, as a TensorDictModule reading ``latent`` and writing ``action`` and
        ``action_mean``.
    """
    hidden = [size.mlp_dim, size.mlp_dim]
    policy = orthogonal_init_(
        TOLDPolicy(size.latent_dim, action_dim, hidden, noise_std, noise_clip)
    )
    return TensorDictModule(policy, in_keys=["latent"], out_keys=["action", "action_mean"])


def make_told_world_model(
    obs_shape: list[int],
    action_dim: int,
    size: TDMPCModelSize,
    noise_std: float = 0.05,
    noise_clip: float = 0.3,
) -> LatentWorldModel:
    """A TOLD world model (``model=told``'s parts) reading ``observation``.

    Args:
        obs_shape: ``[obs_dim]``.
        action_dim: the action size.
        size: the widths.
        noise_std: the policy's noise (the reference's ``min_std``).
        noise_clip: the policy noise's bound.

    Returns:
        The world model.
    """
    return make_tdmpc_world_model(
        "observation",
        obs_shape,
        action_dim,
        size,
        encoder=told_encoder(obs_shape, size),
        dynamics=told_dynamics(action_dim, size),
        reward=told_reward(action_dim, size),
        value=told_value(action_dim, size),
        policy=told_policy(action_dim, size, noise_std, noise_clip),
    )
