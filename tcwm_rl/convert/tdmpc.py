"""TD-MPC's (TOLD's) state dicts into and out of ``tcwm_rl`` models.

``from_tdmpc`` reads a ``TOLD.state_dict()`` of the official TD-MPC
(github.com/nicklashansen/tdmpc, ``src/algorithm/tdmpc.py``; keys ``_encoder.*``,
``_dynamics.*``, ``_reward.*``, ``_pi.*``, ``_Q1.*``, ``_Q2.*``) into a ``LatentWorldModel``
with TOLD's parts (``models/told.py``, ``method=tdmpc``); ``tdmpc_target`` reads its
``model_target`` into a ``TDMPCLoss``'s target encoder and Q-nets. Both also take the file
form that ``TDMPC.save`` writes, ``{"model": ..., "model_target": ...}``
(``load_tdmpc_checkpoint`` loads it). State observations only: ``told_encoder`` has no pixel
encoder.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from pathlib import Path

import torch
from torch import nn

from tcwm_rl.convert.common import CheckpointMismatchError, StateDict, load_tensor_file
from tcwm_rl.models.tdmpc import TDMPCModelSize
from tcwm_rl.models.told import make_told_world_model
from tcwm_rl.models.world_model import LatentWorldModel
from tcwm_rl.modules.told import LatentActionNet, TOLDPolicy, TOLDQPair

# Our part -> the reference's TOLD attribute; the reference's Sequential indices are ours.
_PREFIXES = {"encoder": "_encoder", "dynamics": "_dynamics", "reward": "_reward", "policy": "_pi"}
_Q_PREFIXES = {"q1": "_Q1", "q2": "_Q2"}


def load_tdmpc_checkpoint(path: str | Path) -> dict[str, dict[str, torch.Tensor]]:
    """An official TD-MPC checkpoint file (``TDMPC.save``) as ``{"model", "model_target"}``.

    Args:
        path: the file: ``{"model": ..., "model_target": ...}``, or a bare ``TOLD`` state dict
            (then the target is the model's copy, as ``TDMPC.__init__`` makes it).

    Returns:
        ``{"model": state dict, "model_target": state dict}``.

    Raises:
        FileNotFoundError: if there is no file at ``path``.
        CheckpointMismatchError: if it does not load as tensors or holds no mapping.
    """
    loaded = load_tensor_file(path, "an official TD-MPC .pt (TDMPC.save)")
    return {"model": _model_state(loaded), "model_target": _target_state(loaded)}


def tdmpc_model_size(state_dict: StateDict) -> tuple[TDMPCModelSize, list[int], int]:
    """The widths of a reference ``TOLD`` state dict (state observations).

    Args:
        state_dict: a ``TOLD.state_dict()`` (or ``TDMPC.save``'s ``{"model": ...}``).

    Returns:
        ``(size, obs_shape, action_dim)``; ``size`` has TOLD's ``num_q=2``, ``num_bins=0``
        and no Q dropout.

    Raises:
        CheckpointMismatchError: if it is a pixel TOLD's or not a TOLD's state dict.
    """
    sd = _model_state(state_dict)
    if "_encoder.1.weight" in sd and sd["_encoder.1.weight"].dim() == 4:
        raise CheckpointMismatchError(
            f"_encoder.1.weight {tuple(sd['_encoder.1.weight'].shape)}: a pixel TOLD's conv "
            "encoder; this converter loads state-observation TOLDs (modality=state) only."
        )
    need = ("_encoder.0.weight", "_encoder.2.weight", "_dynamics.0.weight")
    missing = [k for k in need if k not in sd]
    if missing:
        raise CheckpointMismatchError(
            f"not a TD-MPC TOLD state dict: no {', '.join(missing)} "
            f"(found keys like {', '.join(list(sd)[:5])})."
        )
    latent_dim, obs_dim = sd["_encoder.2.weight"].shape[0], sd["_encoder.0.weight"].shape[1]
    size = TDMPCModelSize(
        latent_dim=latent_dim,
        enc_dim=sd["_encoder.0.weight"].shape[0],
        mlp_dim=sd["_dynamics.0.weight"].shape[0],
        num_q=2,
        num_bins=0,
        q_dropout=0.0,
    )
    return size, [obs_dim], sd["_dynamics.0.weight"].shape[1] - latent_dim


def from_tdmpc(
    state_dict: StateDict | Mapping[str, StateDict],
    world_model: LatentWorldModel | None = None,
    *,
    noise_std: float = 0.05,
    noise_clip: float = 0.3,
) -> LatentWorldModel:
    """Load an official ``TOLD.state_dict()`` into a TOLD world model and return it.

    Args:
        state_dict: the ``TOLD`` state dict, or ``TDMPC.save``'s ``{"model": ...}``.
        world_model: the model to load into (built with ``models/told.py``'s parts); None: a
            new one at the state dict's widths (``make_told_world_model``).
        noise_std: the policy's noise when ``world_model`` is None (not in a state dict).
        noise_clip: the policy noise's bound when ``world_model`` is None.

    Returns:
        The loaded world model.

    Raises:
        CheckpointMismatchError: naming every missing, extra or mis-shaped key (expected vs
            found shape), or the part that is not TOLD's.
    """
    sd = _model_state(state_dict)
    if world_model is None:
        size, obs_shape, action_dim = tdmpc_model_size(sd)
        world_model = make_told_world_model(obs_shape, action_dim, size, noise_std, noise_clip)
    targets = dict(_told_targets(world_model))
    _check_keys(sd, targets, "model")
    with torch.no_grad():
        for key, tensor in targets.items():
            tensor.copy_(sd[key].to(tensor.dtype))
    return world_model


def tdmpc_target(state_dict: StateDict | Mapping[str, StateDict], loss: nn.Module) -> None:
    """Load the reference's ``model_target`` into ``loss``'s target networks.

    TD-MPC reads two parts of its EMA target: the encoder (the consistency target) and the
    Q-nets (the TD target); they go into ``loss.target_encoder_params`` and
    ``loss.target_qnet_params``. Its other parts (dynamics, reward, policy) are EMA'd by the
    reference but never read: their keys are checked and not loaded. Call it after building
    the updater: TorchRL's ``SoftUpdate(loss)`` (in ``TDMPCUpdater``) starts by copying the
    online networks into the targets.

    Args:
        state_dict: the ``model_target`` state dict, or ``TDMPC.save``'s
            ``{"model_target": ...}``.
        loss: a ``TDMPCLoss`` with ``target_encoder=True`` over a TOLD world model.

    Raises:
        CheckpointMismatchError: naming every missing, extra or mis-shaped key, or if
            ``loss`` has no target encoder.
    """
    sd = _target_state(state_dict)
    if getattr(loss, "target_encoder_params", None) is None:
        raise CheckpointMismatchError(
            "tdmpc_target: the loss has no target encoder; TD-MPC's consistency target is its "
            "EMA encoder: build TDMPCLoss(..., target_encoder=True) (method=tdmpc)."
        )
    wm = loss.world_model
    targets = dict(_told_targets(wm))
    _check_keys(sd, targets, "model_target")
    names = {
        "encoder": (wm.encoder.module, loss.target_encoder_params),
        "value": (wm.value.module, loss.target_qnet_params),
    }
    with torch.no_grad():
        for part, (module, params) in names.items():
            keys = _part_keys(part, module)
            for key, (name, _) in zip(keys, module.named_parameters(), strict=True):
                tensor = params.get(tuple(name.split(".")))
                tensor.data.copy_(sd[key].to(tensor.dtype))


def to_tdmpc(world_model: LatentWorldModel) -> dict[str, torch.Tensor]:
    """``world_model``'s weights as an official ``TOLD.state_dict()`` (``from_tdmpc``'s inverse).

    Args:
        world_model: a TOLD world model.

    Returns:
        The state dict, in the reference's layout.
    """
    return {key: tensor.detach().clone() for key, tensor in _told_targets(world_model)}


# --- the key map ------------------------------------------------------------------------


def _model_state(state: Mapping) -> StateDict:
    return state["model"] if isinstance(state.get("model"), Mapping) else state


def _target_state(state: Mapping) -> StateDict:
    if isinstance(state.get("model_target"), Mapping):
        return state["model_target"]
    return _model_state(state)


def _part_keys(part: str, module: nn.Module) -> list[str]:
    """The reference keys of ``module``'s parameters, in ``named_parameters`` order."""
    if part == "value":
        return [
            f"{_Q_PREFIXES[name.split('.', 1)[0]]}.{name.split('.', 1)[1]}"
            for name, _ in module.named_parameters()
        ]
    inner = module.net if isinstance(module, LatentActionNet | TOLDPolicy) else module
    return [f"{_PREFIXES[part]}.{name}" for name, _ in inner.named_parameters()]


def _told_targets(wm: LatentWorldModel) -> Iterator[tuple[str, torch.Tensor]]:
    """(reference key, our tensor) for every parameter of ``wm``'s TOLD parts."""
    expected = {
        "encoder": nn.Sequential,
        "dynamics": LatentActionNet,
        "reward": LatentActionNet,
        "value": TOLDQPair,
        "policy": TOLDPolicy,
    }
    for part, kind in expected.items():
        holder = getattr(wm, part)
        module = None if holder is None else holder.module
        if not isinstance(module, kind):
            found = "none" if module is None else type(module).__name__
            raise CheckpointMismatchError(
                f"the model's {part} part is {found}; TD-MPC weights load into TOLD's "
                f"({kind.__name__}): build the model with tcwm_rl.models.told's parts "
                "(model=told) or make_told_world_model."
            )
        params = [p for _, p in module.named_parameters()]
        yield from zip(_part_keys(part, module), params, strict=True)


def _check_keys(sd: StateDict, targets: dict[str, torch.Tensor], what: str) -> None:
    problems = []
    for key, tensor in targets.items():
        if key not in sd:
            problems.append(f"missing {key} (expected shape {tuple(tensor.shape)})")
        elif tuple(sd[key].shape) != tuple(tensor.shape):
            problems.append(
                f"{key}: expected shape {tuple(tensor.shape)}, found {tuple(sd[key].shape)}"
            )
    extra = [k for k in sd if k not in targets]
    problems += [
        f"extra {k} {tuple(getattr(sd[k], 'shape', ()))} (the model has no such part)"
        for k in extra
    ]
    if problems:
        raise CheckpointMismatchError(
            f"the TD-MPC {what} state dict does not fit the model:\n  " + "\n  ".join(problems)
        )
