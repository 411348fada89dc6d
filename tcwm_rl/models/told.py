"""TD-MPC's TOLD parts (nicklashansen/tdmpc ``src/algorithm/tdmpc.py: TOLD``) at the widths of a
``TDMPCModelSize``: the ``model.parts.*`` that ``method=tdmpc`` (``model=told``) names, each a
drop-in for the TD-MPC2 part of the same name (``models/tdmpc.py``).

A multi-task size (``task_dim`` > 0) widens every part's input by the task embedding the world
model concatenates (the encoder's state, each latent). Every part starts as the reference's: orthogonal weights and zero biases
(``helper.py: orthogonal_init``), the reward head's and both Q-nets' last layers at zero.
Reward and Q heads have one output per value with ``model.num_bins: 0`` (TOLD's scalar heads,
trained by squared error) or ``num_bins`` two-hot logits.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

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
from tcwm_rl.modules.encoders import SumFusedEncoder
from tcwm_rl.modules.told import TOLDPixelEncoder


def told_encoder(
    obs_shape: Sequence[int] | Mapping[str, Sequence[int]], size: TDMPCModelSize
) -> nn.Module:
    """TOLD's encoder (``helper.py: enc``) of a state vector or of stacked frames; no norm.

    A state vector ``[obs_dim]``: Linear -> ELU -> Linear to the latent. Frames ``[C, H, W]``:
    ``TOLDPixelEncoder`` (four stride-2 ReLU convs of ``num_channels``, Linear to the latent,
    random shift by ``shift_pad`` as ``shift_in_eval`` says). Orthogonal weights (convs at the
    ReLU gain), zero biases; with ``conv_init="default"`` the convs keep torch's init.

    A mapping key -> shape (``obs=state+pixels``): a ``SumFusedEncoder`` of this function's
    encoder of each shape (each ends in its Linear to the latent), summed, no norm after: TD-MPC's
    fusion (nicklashansen/tdmpc issue #10; MoDem adds an MLP after the sum, not done here).

    Args:
        obs_shape: ``[obs_dim]`` or ``[C, H, W]`` (H = W); or key -> shape for several.
        size: the widths (``enc_dim``, ``latent_dim``; ``num_channels``, ``shift_pad``,
            ``shift_in_eval``, ``conv_init`` for frames).

    Returns:
        The encoder.

    Raises:
        ValueError: if ``obs_shape`` is neither.
    """
    if size.task_dim and (isinstance(obs_shape, Mapping) or len(obs_shape) != 1):
        raise ValueError(
            f"told_encoder: task_dim {size.task_dim} (multi-task) embeds the task into a state "
            f"vector; got observation shape {obs_shape}: use obs=state."
        )
    if isinstance(obs_shape, Mapping):
        return SumFusedEncoder({k: told_encoder(shape, size) for k, shape in obs_shape.items()})
    if len(obs_shape) == 1:
        width = obs_shape[0] + size.task_dim  # multi-task: [obs ; task embedding]
        return orthogonal_init_(elu_mlp(width, [size.enc_dim], size.latent_dim))
    if len(obs_shape) == 3:
        return told_pixel_encoder(obs_shape, size)
    raise ValueError(
        f"told_encoder: observation shape {tuple(obs_shape)}; TOLD's encoder takes a state "
        "vector [obs_dim] (obs=state) or stacked frames [C, H, W] (obs=pixels)."
    )


def told_pixel_encoder(obs_shape: Sequence[int], size: TDMPCModelSize) -> TOLDPixelEncoder:
    """TOLD's pixel encoder for frames ``[C, H, W]`` at ``size``'s widths (``told_encoder``'s).

    Args:
        obs_shape: ``[C, H, W]``, H = W.
        size: the widths.

    Returns:
        The encoder, initialised as the reference's.

    Raises:
        ValueError: if the frames are not square.
    """
    channels, height, width = obs_shape
    if height != width:
        raise ValueError(
            f"told_pixel_encoder: frames {height}x{width}; TOLD's random shift needs square "
            "frames (image_size=N)."
        )
    encoder = orthogonal_init_(
        TOLDPixelEncoder(
            channels,
            size.latent_dim,
            image_size=height,
            channels=size.num_channels,
            shift_pad=size.shift_pad,
            shift_in_eval=size.shift_in_eval,
        )
    )
    if size.conv_init == "default":
        for layer in encoder.modules():
            if isinstance(layer, nn.Conv2d):
                layer.reset_parameters()
    return encoder


def _latent_action_net(action_dim: int, size: TDMPCModelSize, out: int) -> LatentActionNet:
    net = elu_mlp(size.latent_dim + size.task_dim + action_dim, [size.mlp_dim, size.mlp_dim], out)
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
    q = orthogonal_init_(TOLDQPair(size.latent_dim + size.task_dim, action_dim, size.mlp_dim))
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
        TOLDPolicy(size.latent_dim + size.task_dim, action_dim, hidden, noise_std, noise_clip)
    )
    return TensorDictModule(policy, in_keys=["latent"], out_keys=["action", "action_mean"])


def told_decoder(obs_shape: Sequence[int], size: TDMPCModelSize) -> nn.Module:
    """latent -> the state vector (``loss.latent_objective=reconstruction``), TOLD's style.

    The mirror of ``told_encoder``'s state MLP: Linear -> ELU -> Linear, orthogonal init and
    zero biases.
    TOLD has no decoder; this is the part of TD-MPC's reconstruction ablation (its Figure 10),
    whose layout the paper does not give.

    Args:
        obs_shape: ``[obs_dim]``.
        size: the widths (``latent_dim``, ``enc_dim``).

    Returns:
        The decoder.

    Raises:
        ValueError: if ``obs_shape`` is not a state vector's.
    """
    if len(obs_shape) != 1:
        raise ValueError(
            f"told_decoder: observation shape {tuple(obs_shape)}; the decoder here outputs a "
            "state vector [obs_dim] (obs=state)."
        )
    return orthogonal_init_(elu_mlp(size.latent_dim, [size.enc_dim], obs_shape[0]))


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
