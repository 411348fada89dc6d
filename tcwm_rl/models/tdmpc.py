"""Builds TD-MPC2's latent world model at a named size."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import torch
from torch import nn

from tcwm_rl.models.parts import as_part, check_part_names
from tcwm_rl.models.world_model import LatentWorldModel
from tcwm_rl.modules import (
    ConvEncoder,
    LatentActionMLP,
    QEnsemble,
    SimNorm,
    StateEncoder,
    TanhGaussianPolicy,
    head_width,
    make_codec,
    mlp,
    trunc_normal_init_,
    zero_last_layer_,
)
from tcwm_rl.modules.encoders import SumFusedEncoder
from tcwm_rl.modules.task import TaskEmbedding


@dataclass(frozen=True)
class TDMPCModelSize:
    """Widths of a TD-MPC2 model (``tcwm_rl/configs/tdmpc/model/*.yaml`` hold the named sizes)."""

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
    # the pixel encoder's options, TD-MPC2's by default (common/layers.py: conv, ShiftAug):
    # shift by up to 3 px, in eval mode too (ShiftAug has no switch), torch's conv init
    shift_pad: int = 3
    shift_in_eval: bool = True
    conv_init: str = "default"
    # multi-task (TD-MPC2's task_dim): the task embedding's width, added to the input of the
    # state encoder and to the latent input of every other part; 0: single-task
    task_dim: int = 0


def tdmpc_encoder(
    obs_shape: Sequence[int] | Mapping[str, Sequence[int]], size: TDMPCModelSize
) -> nn.Module:
    """TD-MPC2's encoder: an MLP for a state vector, a conv net for stacked frames.

    Both end in SimNorm. For frames, a latent narrower or wider than the conv output (512 at
    64x64) adds a projection, an extension: TD-MPC2's pixel latent is the conv output.

    Several modalities (``obs_shape`` a mapping, ``obs=state+pixels``): a ``SumFusedEncoder``
    of one encoder per key, each ending in a plain Linear to the latent width (the state MLP
    without its SimNorm, the conv net's ``out_norm=False``), then LayerNorm -> SimNorm after
    the sum, as the single encoders end. An extension: TD-MPC2 has one modality.

    Args:
        obs_shape: the observation shape: ``[D]`` (state vector) or ``[C, H, W]`` (stacked
            frames); or observation key -> shape, in the order the encoder reads them.
        size: the model's widths (the conv net is a ``ConvEncoder`` with ``size.shift_pad``,
            ``shift_in_eval``, ``conv_init``; ``model=cpu`` sets its own,
            ``configs/tdmpc/model/cpu.yaml``).

    Returns:
        The encoder.

    Raises:
        ValueError: if ``obs_shape`` (or a mapping's shape) is neither ``[D]`` nor
            ``[C, H, W]``.
    """
    if size.task_dim and not (not isinstance(obs_shape, Mapping) and len(obs_shape) == 1):
        raise ValueError(
            f"tdmpc_encoder: task_dim {size.task_dim} (multi-task) embeds the task into a state "
            f"vector, as TD-MPC2 does; got observation shape {obs_shape}."
        )
    if isinstance(obs_shape, Mapping):
        out = nn.Sequential(nn.LayerNorm(size.latent_dim), SimNorm(size.simnorm_group))
        branches = {k: _tdmpc_projection(shape, size) for k, shape in obs_shape.items()}
        return SumFusedEncoder(branches, out)
    if len(obs_shape) == 1:
        hidden = [size.enc_dim] * max(size.num_enc_layers - 1, 1)
        encoder = StateEncoder(
            obs_shape[0] + size.task_dim, size.latent_dim, hidden, size.simnorm_group
        )
        return trunc_normal_init_(encoder)
    if len(obs_shape) == 3:
        return _conv_encoder(obs_shape, size, out_norm=True)
    raise ValueError(
        f"tdmpc_encoder: observation shape {tuple(obs_shape)}; expected [obs_dim] (state) or "
        "[C, H, W] (pixels)."
    )


def _conv_encoder(obs_shape: Sequence[int], size: TDMPCModelSize, out_norm: bool) -> ConvEncoder:
    """The conv net of ``size`` for frames ``[C, H, W]``; ``out_norm``: ending in LayerNorm ->
    SimNorm (the pixel encoder), else in the plain projection (a fused encoder's branch)."""
    return ConvEncoder(
        obs_shape[0],
        size.latent_dim,
        image_size=obs_shape[-1],
        channels=size.num_channels,
        shift_pad=size.shift_pad,
        shift_in_eval=size.shift_in_eval,
        conv_init=size.conv_init,
        simnorm_group=size.simnorm_group,
        out_norm=out_norm,
    )


def _tdmpc_projection(obs_shape: Sequence[int], size: TDMPCModelSize) -> nn.Module:
    """One modality's branch of the fused encoder: its features, projected to the latent width
    by a plain Linear (no norm)."""
    if len(obs_shape) == 1:
        hidden = [size.enc_dim] * max(size.num_enc_layers - 1, 1)
        return trunc_normal_init_(mlp(obs_shape[0], hidden, size.latent_dim))
    if len(obs_shape) == 3:
        return _conv_encoder(obs_shape, size, out_norm=False)
    raise ValueError(
        f"tdmpc_encoder: observation shape {tuple(obs_shape)} in a mapping of shapes; expected "
        "[obs_dim] (state) or [C, H, W] (pixels)."
    )


# Every default part starts as the reference's (``common/init.py: weight_init``):
# trunc-normal(0.02) Linear weights, zero biases, and the reward and Q heads at zero.


def tdmpc_dynamics(action_dim: int, size: TDMPCModelSize) -> nn.Module:
    """(latent, action) -> next latent, through SimNorm.

    Args:
        action_dim: the action size.
        size: the model's widths.

    Returns:
        The dynamics.
    """
    hidden = [size.mlp_dim, size.mlp_dim]
    return trunc_normal_init_(
        LatentActionMLP(
            size.latent_dim + size.task_dim,
            action_dim,
            hidden,
            size.latent_dim,
            SimNorm(size.simnorm_group),
        )
    )


def tdmpc_reward(action_dim: int, size: TDMPCModelSize) -> nn.Module:
    """(latent, action) -> two-hot reward logits; the last layer starts at zero.

    Args:
        action_dim: the action size.
        size: the model's widths.

    Returns:
        The reward head.
    """
    hidden = [size.mlp_dim, size.mlp_dim]
    width = size.latent_dim + size.task_dim
    head = LatentActionMLP(width, action_dim, hidden, head_width(size.num_bins))
    return zero_last_layer_(trunc_normal_init_(head))


def tdmpc_value(action_dim: int, size: TDMPCModelSize) -> nn.Module:
    """(latent, action) -> two-hot logits of ``num_q`` Q-nets ``[num_q, ..., num_bins]``.

    Each head starts at zero.

    Args:
        action_dim: the action size.
        size: the model's widths.

    Returns:
        The Q ensemble.
    """
    hidden = [size.mlp_dim, size.mlp_dim]
    width = head_width(size.num_bins)
    latent = size.latent_dim + size.task_dim
    q = QEnsemble(latent, action_dim, hidden, size.num_q, width, size.q_dropout)
    return zero_last_layer_(trunc_normal_init_(q))


def tdmpc_policy(action_dim: int, size: TDMPCModelSize) -> nn.Module:
    """The tanh-Gaussian policy prior.

    latent -> (action, action_mean, log_std, log_prob, gaussian_log_prob).

    Args:
        action_dim: the action size.
        size: the model's widths.

    Returns:
        The policy.
    """
    hidden = [size.mlp_dim, size.mlp_dim]
    return trunc_normal_init_(
        TanhGaussianPolicy(
            size.latent_dim + size.task_dim,
            action_dim,
            hidden,
            size.log_std_min,
            size.log_std_max,
        )
    )


def tdmpc_termination(action_dim: int, size: TDMPCModelSize) -> nn.Module:
    """latent -> termination logit ``[..., 1]`` (the reference's ``episodic`` head).

    Args:
        action_dim: unused (the head reads the latent only).
        size: the model's widths.

    Returns:
        The termination head.
    """
    del action_dim
    width = size.latent_dim + size.task_dim
    return trunc_normal_init_(mlp(width, [size.mlp_dim, size.mlp_dim], 1))


def tdmpc_decoder(obs_shape: Sequence[int], size: TDMPCModelSize) -> nn.Module:
    """latent -> the state vector ``[..., obs_dim]`` (``loss.latent_objective=reconstruction``).

    The state encoder's mirror: ``NormedLinear`` (Mish + LayerNorm) layers of ``enc_dim``, then
    a plain Linear to the observation; trunc-normal(0.02) init, as every TD-MPC2 part. TD-MPC2
    has no decoder: this is the part the reconstruction ablation of TD-MPC (its Figure 10) adds.

    Args:
        obs_shape: ``[obs_dim]``.
        size: the model's widths (``latent_dim``, ``enc_dim``, ``num_enc_layers``).

    Returns:
        The decoder.

    Raises:
        ValueError: if ``obs_shape`` is not a state vector's.
    """
    if len(obs_shape) != 1:
        raise ValueError(
            f"tdmpc_decoder: observation shape {tuple(obs_shape)}; the reconstruction decoder "
            "here outputs a state vector [obs_dim] (obs=state); for frames give your own "
            "model.parts.decoder."
        )
    hidden = [size.enc_dim] * max(size.num_enc_layers - 1, 1)
    return trunc_normal_init_(mlp(size.latent_dim, hidden, obs_shape[0]))


# The TensorDict keys each part reads and writes ("obs" stands for the observation key).
PART_KEYS: dict[str, tuple[list[str], list]] = {
    "encoder": (["obs"], ["latent"]),
    "dynamics": (["latent", "action"], [("next", "latent")]),
    "reward": (["latent", "action"], ["reward_logits"]),
    "value": (["latent", "action"], ["q_logits"]),
    "policy": (["latent"], ["action", "action_mean", "log_std", "log_prob", "gaussian_log_prob"]),
    "termination": (["latent"], ["termination_logit"]),
    "decoder": (["latent"], ["reconstruction"]),
}
DEFAULT_PARTS = {
    "encoder": tdmpc_encoder,
    "dynamics": tdmpc_dynamics,
    "reward": tdmpc_reward,
    "value": tdmpc_value,
    "policy": tdmpc_policy,
}
# Built only for an episodic task (``episodic=True``), as the reference's ``_termination``.
EPISODIC_PARTS = {"termination": tdmpc_termination}
# Built only for the reconstruction objective (``reconstruction=True``); called with obs_shape.
RECONSTRUCTION_PARTS = {"decoder": tdmpc_decoder}


def make_tdmpc_world_model(
    obs_key: str | Sequence[str],
    obs_shape: Sequence[int] | Mapping[str, Sequence[int]],
    action_dim: int,
    size: TDMPCModelSize,
    episodic: bool = False,
    reconstruction: bool = False,
    num_tasks: int = 0,
    action_dims: Sequence[int] | None = None,
    **parts: nn.Module,
) -> LatentWorldModel:
    """TD-MPC2 world model for a state vector or stacked uint8 frames.

    Keys: encoder ``obs_key -> latent``; dynamics ``latent, action -> ("next", "latent")``;
    reward ``-> reward_logits``; value ``-> q_logits``; policy ``latent -> action, ...``;
    termination (``episodic`` only) ``latent -> termination_logit``; decoder (``reconstruction``
    only) ``latent -> reconstruction``.

    Args:
        obs_key: the observation key: ``"observation"`` (a state vector) or ``"pixels"``
            (stacked uint8 frames); or the keys the encoder reads, in its order
            (``["observation", "pixels"]``: obs=state+pixels).
        obs_shape: the observation shape: ``[D]`` (state) or ``[C, H, W]`` (frames); with
            several keys, key -> shape in ``obs_key``'s order (the default encoder then fuses
            one encoder per key, ``tdmpc_encoder``).
        action_dim: the action size.
        size: the model's widths.
        episodic: add the termination head (tasks whose episodes can end early).
        reconstruction: add the observation decoder (``TDMPCLoss(latent_objective=
            "reconstruction")``; ``tdmpc_decoder`` by default).
        num_tasks: with ``size.task_dim`` > 0, the tasks of a multi-task model (TD-MPC2's
            ``task_emb``): a ``TaskEmbedding(num_tasks, task_dim)`` and action masks; the
            observations are the tasks' zero-padded to ``obs_shape``, the actions
            ``action_dim`` wide. 0: single-task.
        action_dims: each task's action size (its mask's leading ones); None: ``action_dim``
            for every task.
        parts: replacements for ``encoder``, ``dynamics``, ``reward``, ``value``, ``policy``,
            ``termination`` or ``decoder`` (an ``nn.Module`` taking and returning that part's tensors, or
            a TensorDictModule with its keys); the others are TD-MPC2's (``tdmpc_encoder``, ...).

    Returns:
        The world model.

    Raises:
        TypeError: if a part's name is unknown or a part is not a module.
        ValueError: if a termination part is given without ``episodic=True`` or a decoder
            without ``reconstruction=True``, a mapping of shapes has other keys than
            ``obs_key``, or ``num_tasks`` / ``action_dims`` do not fit ``size.task_dim`` and
            ``action_dim``.
    """
    obs_keys = [obs_key] if isinstance(obs_key, str) else list(obs_key)
    if isinstance(obs_shape, Mapping) and list(obs_shape) != obs_keys:
        raise ValueError(
            f"make_tdmpc_world_model: obs_shape's keys {list(obs_shape)} must be obs_key "
            f"{obs_keys}, in the same order (the order the encoder reads them)."
        )
    known = {**DEFAULT_PARTS, **EPISODIC_PARTS, **RECONSTRUCTION_PARTS}
    check_part_names(parts, known, "make_tdmpc_world_model")
    if "termination" in parts and not episodic:
        raise ValueError("make_tdmpc_world_model: a termination part needs episodic=True.")
    if "decoder" in parts and not reconstruction:
        raise ValueError("make_tdmpc_world_model: a decoder part needs reconstruction=True.")
    modules = {}
    names = {
        **DEFAULT_PARTS,
        **(EPISODIC_PARTS if episodic else {}),
        **(RECONSTRUCTION_PARTS if reconstruction else {}),
    }
    for name, default in names.items():
        module = parts.get(name)
        if module is None:
            from_obs = name in ("encoder", "decoder")
            module = default(obs_shape, size) if from_obs else default(action_dim, size)
        in_keys, out_keys = PART_KEYS[name]
        in_keys = [key for k in in_keys for key in (obs_keys if k == "obs" else [k])]
        modules[name] = as_part(name, module, in_keys, out_keys)
    codec = make_codec(size.num_bins, size.vmin, size.vmax)
    tasks = _task_parts(size.task_dim, num_tasks, action_dim, action_dims)
    return LatentWorldModel(**modules, two_hot=codec, **tasks)


def _task_parts(
    task_dim: int, num_tasks: int, action_dim: int, action_dims: Sequence[int] | None
) -> dict:
    """A multi-task model's ``task_embedding`` and ``action_masks`` (none for single-task)."""
    if (task_dim > 0) != (num_tasks > 0) or (action_dims is not None and not num_tasks):
        raise ValueError(
            f"make_tdmpc_world_model: a multi-task model needs size.task_dim > 0 and "
            f"num_tasks > 0 (and action_dims only with them), got task_dim {task_dim}, "
            f"num_tasks {num_tasks}, action_dims {action_dims}."
        )
    if not num_tasks:
        return {}
    dims = [action_dim] * num_tasks if action_dims is None else list(action_dims)
    if len(dims) != num_tasks or not all(1 <= d <= action_dim for d in dims):
        raise ValueError(
            f"make_tdmpc_world_model: action_dims must give {num_tasks} sizes in "
            f"[1, action_dim={action_dim}], got {dims}."
        )
    masks = (torch.arange(action_dim) < torch.tensor(dims)[:, None]).float()
    return {"task_embedding": TaskEmbedding(num_tasks, task_dim), "action_masks": masks}
