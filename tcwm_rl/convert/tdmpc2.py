"""TD-MPC2's state dicts into and out of ``tcwm_rl`` models.

``from_tdmpc2`` reads a ``WorldModel.state_dict()`` of the official TD-MPC2
(github.com/nicklashansen/tdmpc2; its ``TDMPC2.save`` writes ``{"model": state_dict}``), in
the current layout (``_Qs.params.0.weight``) or the older one its released checkpoints use
(``_Qs.params.0``), into a ``LatentWorldModel`` built by ``make_tdmpc_world_model``.

Multi-task checkpoints (mt30 / mt80: ``_task_emb.weight`` ``[num_tasks, task_dim]``,
``_action_masks`` ``[num_tasks, action_dim]``, first layers ``task_dim`` wider) load into a
task-conditioned model (``TDMPCModelSize.task_dim``, ``num_tasks``); the reference
concatenates ``[x ; task_emb]`` before the action (``[z ; task_emb ; a]``), as ours does, so
every weight copies as it is.
"""

from __future__ import annotations

import re
from collections.abc import Iterator
from pathlib import Path

import torch
from torch import nn

from tcwm_rl.convert.common import CheckpointMismatchError, StateDict, load_tensor_file
from tcwm_rl.models.tdmpc import TDMPCModelSize, make_tdmpc_world_model
from tcwm_rl.models.world_model import LatentWorldModel
from tcwm_rl.modules.ensemble import EnsembleLayerNorm, EnsembleLinear, QEnsemble

_LEGACY_FIELDS = ("weight", "bias", "ln.weight", "ln.bias")
# written by tensordict for its parameter containers; they hold no numbers
_BOOKKEEPING = re.compile(r"(__batch_size|__device)$|^_(detach_|target_)?Qs\.module\.")


def load_tdmpc2_state_dict(path: str | Path) -> dict[str, torch.Tensor]:
    """The model state dict of an official TD-MPC2 checkpoint file.

    Args:
        path: the checkpoint file (``{"model": ...}`` or a bare state dict).

    Returns:
        The model state dict, in the current key layout.
    """
    loaded = load_tensor_file(path, "an official TD-MPC2 .pt (TDMPC2.save)")
    return tdmpc2_current_layout(loaded.get("model", loaded))


def tdmpc2_current_layout(state_dict: StateDict) -> dict[str, torch.Tensor]:
    """A state dict in the current key layout, tensors only.

    The older ``_Qs.params.<n>`` / ``_target_Qs.params.<n>`` keys are renamed as the
    reference's ``common/layers.py: api_model_conversion`` does.

    Args:
        state_dict: a reference state dict, in the current or the older layout.

    Returns:
        Its tensors, in the current key layout.
    """
    out: dict[str, torch.Tensor] = {}
    for key, value in state_dict.items():
        if not torch.is_tensor(value) or _BOOKKEEPING.search(key):
            continue
        legacy = re.fullmatch(r"_(target_)?Qs\.params\.(\d+)", key)
        if legacy:
            num = int(legacy.group(2))
            field = f"{num // 4}.{_LEGACY_FIELDS[num % 4]}"
            key = f"_{legacy.group(1) or ''}Qs{'_' if legacy.group(1) else '.'}params.{field}"
        out[key] = value
    return out


def tdmpc2_num_tasks(state_dict: StateDict) -> int:
    """The number of tasks of a reference state dict (its task embedding's rows; 0: single-task).

    Args:
        state_dict: a reference state dict.

    Returns:
        The number of tasks, 0 for a single-task checkpoint.
    """
    emb = state_dict.get("_task_emb.weight")
    return 0 if emb is None else int(emb.shape[0])


def tdmpc2_model_size(
    state_dict: StateDict, simnorm_group: int = 8, q_dropout: float = 0.01
) -> tuple[TDMPCModelSize, list[int], int, bool]:
    """The sizes of a reference state dict (current layout), single- or multi-task.

    ``simnorm_group`` and ``q_dropout`` are not in a state dict: give the run's. A multi-task
    one's ``size.task_dim`` is its embedding's width, ``obs_shape`` the padded observation
    (the first layer's inputs less ``task_dim``) and ``action_dim`` the widest task's
    (``tdmpc2_num_tasks`` gives the tasks).

    Args:
        state_dict: a reference state dict.
        simnorm_group: the run's SimNorm group size (the reference's default: 8).
        q_dropout: the run's Q-net dropout (the reference's default: 0.01).

    Returns:
        ``(size, obs_shape, action_dim, episodic)``.

    Raises:
        CheckpointMismatchError: if the state dict is not a TD-MPC2 world model's, or a
            multi-task one whose first layers leave no room for its task embedding or that
            encodes pixels.
    """
    sd = tdmpc2_current_layout(state_dict)
    task_dim = int(sd["_task_emb.weight"].shape[1]) if "_task_emb.weight" in sd else 0
    need = ("_dynamics.0.weight", "_dynamics.2.weight", "_reward.2.weight", "_Qs.params.0.weight")
    missing = [k for k in need if k not in sd]
    if missing:
        raise CheckpointMismatchError(
            f"not a TD-MPC2 world-model state dict: no {', '.join(missing)} "
            f"(found keys like {', '.join(list(sd)[:5])})."
        )
    latent_dim = sd["_dynamics.2.weight"].shape[0]
    if "_encoder.state.0.weight" in sd:
        layers = _count_layers(sd, "_encoder.state")
        obs_shape = [sd["_encoder.state.0.weight"].shape[1] - task_dim]
        enc_dim, num_enc_layers = sd["_encoder.state.0.weight"].shape[0], max(layers, 2)
    elif "_encoder.rgb.2.weight" in sd and not task_dim:
        conv = sd["_encoder.rgb.2.weight"]
        obs_shape, enc_dim, num_enc_layers = [conv.shape[1], 64, 64], 256, 2
    else:
        raise CheckpointMismatchError(
            "TD-MPC2 state dict: no encoder (_encoder.state.* or, single-task, _encoder.rgb.*)."
        )
    log_std_min = float(sd.get("log_std_min", torch.tensor(-10.0)))
    size = TDMPCModelSize(
        latent_dim=latent_dim,
        enc_dim=enc_dim,
        mlp_dim=sd["_dynamics.0.weight"].shape[0],
        num_enc_layers=num_enc_layers,
        num_q=sd["_Qs.params.0.weight"].shape[0],
        num_bins=sd["_reward.2.weight"].shape[0],
        simnorm_group=simnorm_group,
        q_dropout=q_dropout,
        num_channels=sd["_encoder.rgb.2.weight"].shape[0] if "_encoder.rgb.2.weight" in sd else 32,
        log_std_min=log_std_min,
        log_std_max=log_std_min + float(sd.get("log_std_dif", torch.tensor(12.0))),
        task_dim=task_dim,
    )
    action_dim = sd["_dynamics.0.weight"].shape[1] - latent_dim - task_dim
    if task_dim and (obs_shape[0] < 1 or action_dim < 1):
        emb = tuple(sd["_task_emb.weight"].shape)
        raise CheckpointMismatchError(
            f"_task_emb.weight: a multi-task TD-MPC2 checkpoint ({emb[0]} tasks, task embedding "
            f"{task_dim}-dim, shape {emb}) whose _encoder.state.0.weight "
            f"{tuple(sd['_encoder.state.0.weight'].shape)} and _dynamics.0.weight "
            f"{tuple(sd['_dynamics.0.weight'].shape)} leave no room for it (their inputs are "
            "obs_dim + task_dim and latent_dim + task_dim + action_dim): not a consistent "
            "multi-task state dict."
        )
    return size, obs_shape, action_dim, "_termination.0.weight" in sd


def from_tdmpc2(
    state_dict: StateDict,
    world_model: LatentWorldModel | None = None,
    *,
    simnorm_group: int = 8,
    q_dropout: float = 0.01,
) -> LatentWorldModel:
    """Load an official TD-MPC2 ``WorldModel`` state dict into a world model and return it.

    A multi-task state dict goes into a task-conditioned model (``task_dim`` and
    ``num_tasks`` as its ``_task_emb.weight``), its ``_action_masks`` into the model's (a
    state dict without them keeps the model's own, as the reference's
    ``api_model_conversion`` takes them from the model it loads into).

    Args:
        state_dict: the official ``WorldModel`` state dict.
        world_model: the model to load into; None: built from the state dict's own sizes
            (multi-task: its task embedding's).
        simnorm_group: the SimNorm group size when ``world_model`` is None.
        q_dropout: the Q-net dropout when ``world_model`` is None.

    Returns:
        The loaded world model.

    Raises:
        CheckpointMismatchError: naming every missing, extra or mis-shaped key (expected vs
            found shape, in the reference's layout); a multi-task state dict into a
            single-task model or the reverse is named by ``_task_emb.weight``.
    """
    sd = tdmpc2_current_layout(state_dict)
    if world_model is None:
        size, obs_shape, action_dim, episodic = tdmpc2_model_size(sd, simnorm_group, q_dropout)
        obs_key = "observation" if len(obs_shape) == 1 else "pixels"
        world_model = make_tdmpc_world_model(
            obs_key, obs_shape, action_dim, size, episodic, num_tasks=tdmpc2_num_tasks(sd)
        )
    _check_tasks(sd, world_model)
    targets = dict(_tdmpc2_targets(world_model))
    _check_keys(sd, targets, world_model)
    with torch.no_grad():
        for key, (tensor, to_ours) in targets.items():
            tensor.copy_(to_ours(sd[key]).to(tensor.dtype))
        if "_action_masks" in sd:
            world_model.action_masks.copy_(sd["_action_masks"])
    return world_model


def tdmpc2_target_q(state_dict: StateDict, qnet: QEnsemble) -> dict[str, torch.Tensor]:
    """The reference's target Q-nets (``_target_Qs_params.*``) as a state dict of ``qnet``.

    To load into a loss's target parameters; the online Q-nets' values when the state dict has
    no target (a model saved without one).

    Args:
        state_dict: a reference state dict.
        qnet: the Q ensemble whose layout (our ``QEnsemble`` layout) the result takes.

    Returns:
        The target Q-nets' tensors, keyed by ``qnet``'s parameter names.

    Raises:
        CheckpointMismatchError: if a key is missing (nor the online Q-net) or mis-shaped.
    """
    sd = tdmpc2_current_layout(state_dict)
    out = {}
    for key, (tensor, to_ours) in _qnet_targets(qnet, "_target_Qs_params").items():
        source = sd.get(key, sd.get(key.replace("_target_Qs_params", "_Qs.params")))
        if source is None:
            raise CheckpointMismatchError(f"TD-MPC2 state dict: no {key} (nor the online Q-net).")
        _check_shape(key, tensor, to_ours, source)
        out[_param_name(qnet, tensor)] = to_ours(source).to(tensor.dtype)
    return out


def to_tdmpc2(world_model: LatentWorldModel) -> dict[str, torch.Tensor]:
    """``world_model``'s weights as an official ``WorldModel.state_dict()``.

    The inverse of ``from_tdmpc2``; the detached and target Q-nets are copies of the online ones,
    and ``log_std_min`` / ``log_std_dif`` the policy's bounds.

    Args:
        world_model: the model to export.

    Returns:
        The state dict, in the reference's layout.
    """
    out = {}
    for key, (tensor, to_ours) in _tdmpc2_targets(world_model):
        out[key] = _to_reference(tensor.detach(), to_ours).clone()
    for key in [k for k in out if k.startswith("_Qs.params.")]:
        field = key[len("_Qs.params.") :]
        out[f"_detach_Qs_params.{field}"] = out[key]
        out[f"_target_Qs_params.{field}"] = out[key].clone()
    if world_model.task_conditioned:
        out["_action_masks"] = world_model.action_masks.detach().clone()
    policy = world_model.policy.module
    out["log_std_min"] = torch.tensor(policy.log_std_min)
    out["log_std_dif"] = torch.tensor(policy.log_std_max - policy.log_std_min)
    return out


# --- the key map ------------------------------------------------------------------------


def _tdmpc2_targets(wm: LatentWorldModel) -> Iterator[tuple[str, tuple]]:
    """(reference key, (our tensor, reference -> our layout)) for every tensor of ``wm``
    (but the action masks, which are optional)."""
    if wm.task_embedding is not None:
        yield "_task_emb.weight", (wm.task_embedding.embedding.weight, _same)
    encoder = wm.encoder.module
    convs = [m for m in encoder.modules() if isinstance(m, nn.Conv2d)]
    if convs:  # the reference's Sequential: ShiftAug, Preprocess, then conv/ReLU pairs
        if any(isinstance(m, nn.Linear) for m in encoder.modules()):
            raise CheckpointMismatchError(
                "the model's pixel encoder projects the conv features to its latent "
                "(latent_dim != 512); the reference's has no projection: build it with "
                "latent_dim 512."
            )
        for i, conv in enumerate(convs):
            yield f"_encoder.rgb.{2 + 2 * i}.weight", (conv.weight, _same)
            yield f"_encoder.rgb.{2 + 2 * i}.bias", (conv.bias, _same)
    else:
        yield from _mlp_targets(encoder, "_encoder.state")
    for name, prefix in (("dynamics", "_dynamics"), ("reward", "_reward"), ("policy", "_pi")):
        yield from _mlp_targets(getattr(wm, name).module, prefix)
    if wm.termination is not None:
        yield from _mlp_targets(wm.termination.module, "_termination")
    qnet = wm.value.module
    if not isinstance(qnet, QEnsemble):
        raise CheckpointMismatchError(
            f"the model's value part is a {type(qnet).__name__}; TD-MPC2 weights load into a "
            "QEnsemble."
        )
    yield from _qnet_targets(qnet, "_Qs.params").items()


def _mlp_targets(module: nn.Module, prefix: str) -> Iterator[tuple[str, tuple]]:
    """The reference's ``mlp``: layer ``i`` a Linear (``weight``, ``bias``) and, but for a
    plain output layer, its LayerNorm (``ln.weight``, ``ln.bias``)."""
    linears = [m for m in module.modules() if isinstance(m, nn.Linear)]
    norms = [m for m in module.modules() if isinstance(m, nn.LayerNorm)]
    for i, linear in enumerate(linears):
        yield f"{prefix}.{i}.weight", (linear.weight, _same)
        yield f"{prefix}.{i}.bias", (linear.bias, _same)
        if i < len(norms):
            yield f"{prefix}.{i}.ln.weight", (norms[i].weight, _same)
            yield f"{prefix}.{i}.ln.bias", (norms[i].bias, _same)


def _qnet_targets(qnet: QEnsemble, prefix: str) -> dict[str, tuple]:
    """The reference's stacked ensemble: weights ``[Q, out, in]`` (ours ``[Q, in, out]``),
    biases and LayerNorm affines ``[Q, out]`` (ours ``[Q, 1, out]``)."""
    linears = [m for m in qnet.modules() if isinstance(m, EnsembleLinear)]
    norms = [m for m in qnet.modules() if isinstance(m, EnsembleLayerNorm)]
    out = {}
    for i, linear in enumerate(linears):
        out[f"{prefix}.{i}.weight"] = (linear.weight, _transpose_last)
        out[f"{prefix}.{i}.bias"] = (linear.bias, _unsqueeze_member)
        if i < len(norms):
            out[f"{prefix}.{i}.ln.weight"] = (norms[i].weight, _unsqueeze_member)
            out[f"{prefix}.{i}.ln.bias"] = (norms[i].bias, _unsqueeze_member)
    return out


def _count_layers(sd: StateDict, prefix: str) -> int:
    """How many layers ``<prefix>.<i>.weight`` the reference's ``mlp`` at ``prefix`` has."""
    return len(
        {k.split(".")[2] for k in sd if k.startswith(prefix + ".") and k.endswith(".weight")}
    )


def _same(x: torch.Tensor) -> torch.Tensor:
    return x


def _transpose_last(x: torch.Tensor) -> torch.Tensor:
    return x.transpose(-1, -2) if x.dim() == 3 else x


def _unsqueeze_member(x: torch.Tensor) -> torch.Tensor:
    return x.unsqueeze(1) if x.dim() == 2 else x


def _to_reference(x: torch.Tensor, to_ours) -> torch.Tensor:
    if to_ours is _transpose_last:
        return x.transpose(-1, -2)
    if to_ours is _unsqueeze_member:
        return x.squeeze(1)
    return x


def _param_name(module: nn.Module, tensor: torch.Tensor) -> str:
    return next(name for name, p in module.named_parameters() if p is tensor)


def _expected_shape(tensor: torch.Tensor, to_ours) -> tuple[int, ...]:
    """``tensor``'s shape in the reference's layout."""
    if to_ours is _transpose_last:
        return (tensor.shape[0], tensor.shape[2], tensor.shape[1])
    if to_ours is _unsqueeze_member:
        return (tensor.shape[0], tensor.shape[2])
    return tuple(tensor.shape)


def _check_shape(key: str, tensor: torch.Tensor, to_ours, source: torch.Tensor) -> None:
    expected = _expected_shape(tensor, to_ours)
    if tuple(source.shape) != expected:
        raise CheckpointMismatchError(
            f"{key}: expected shape {expected}, found {tuple(source.shape)}."
        )


def _check_tasks(sd: StateDict, wm: LatentWorldModel) -> None:
    """A multi-task state dict for a task-conditioned model, a single-task one for a
    single-task model; the action masks' shape."""
    emb = wm.task_embedding
    if "_task_emb.weight" in sd and emb is None:
        shape = tuple(sd["_task_emb.weight"].shape)
        raise CheckpointMismatchError(
            f"_task_emb.weight: a multi-task TD-MPC2 checkpoint ({shape[0]} tasks, task "
            f"embedding {shape[1]}-dim, shape {shape}) into a single-task model (no task "
            f"embedding): build the model with task_dim={shape[1]} and num_tasks={shape[0]} "
            "(from_tdmpc2(state_dict) without a model does)."
        )
    if "_task_emb.weight" not in sd and emb is not None:
        shape = tuple(emb.embedding.weight.shape)
        raise CheckpointMismatchError(
            f"missing _task_emb.weight (expected shape {shape}): a single-task TD-MPC2 "
            f"checkpoint into a multi-task model ({shape[0]} tasks, task_dim {shape[1]}); "
            "build a single-task model (task_dim=0) for it."
        )
    if "_action_masks" in sd and emb is not None:
        expected = tuple(wm.action_masks.shape)
        if tuple(sd["_action_masks"].shape) != expected:
            raise CheckpointMismatchError(
                f"_action_masks: expected shape {expected}, found "
                f"{tuple(sd['_action_masks'].shape)}."
            )


def _check_keys(sd: StateDict, targets: dict, wm: LatentWorldModel) -> None:
    problems = []
    for key, (tensor, to_ours) in targets.items():
        if key not in sd:
            problems.append(f"missing {key} (expected shape {_expected_shape(tensor, to_ours)})")
        elif tuple(sd[key].shape) != _expected_shape(tensor, to_ours):
            problems.append(
                f"{key}: expected shape {_expected_shape(tensor, to_ours)}, "
                f"found {tuple(sd[key].shape)}"
            )
    # the detached and target copies of the Q-nets (tdmpc2_target_q) and the policy bounds
    known = re.compile(r"^_(detach|target)_Qs_params\.|^log_std_(min|dif)$|^_action_masks$")
    extra = [k for k in sd if k not in targets and not known.search(k)]
    problems += [f"extra {k} {tuple(sd[k].shape)} (the model has no such part)" for k in extra]
    policy = wm.policy.module
    bounds = {
        "log_std_min": policy.log_std_min,
        "log_std_dif": policy.log_std_max - policy.log_std_min,
    }
    for key, ours in bounds.items():
        if key in sd and float(sd[key]) != float(ours):
            problems.append(
                f"{key}: the model's policy has {ours}, the checkpoint {float(sd[key])}"
            )
    if problems:
        raise CheckpointMismatchError(
            "the TD-MPC2 state dict does not fit the model:\n  " + "\n  ".join(problems)
        )
