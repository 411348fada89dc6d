"""LeWorldModel's state dicts (galilai-group/stable-worldmodel) into ``tcwm_rl`` models.

The reference saves ``LeWM.state_dict()`` (``stable_worldmodel/wm/utils.py: save_pretrained``:
a ``.pt`` file beside a ``config.json`` of the model's hydra config). Its parts and ours:

- ``encoder.*``: HuggingFace's ``ViTModel`` (``stable_pretraining.backbone.utils.vit_hf``;
  transformers 5 keys ``encoder.layers.<i>.attention.q_proj``..., transformers 4 keys
  ``encoder.encoder.layer.<i>.attention.attention.query``...) -> our ``ViT`` (fused QKV);
- ``projector.net.*`` -> the encoder's ``Projector``;
- ``predictor.*`` (``module.Predictor``: positions, ``transformer.layers.<i>`` AdaLN-zero
  blocks with a LayerNorm inside attention and MLP, final norm), ``action_encoder.*``
  (``module.Embedder``: a kernel-1 Conv1d, then an MLP) and ``pred_proj.net.*`` -> our
  ``ActionConditionedPredictor`` in LeWM's layout (``PredictorLayout`` as ``model=paper``).
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Callable, Iterator, Mapping
from pathlib import Path
from typing import Any

import torch

from tcwm_rl.convert.common import CheckpointMismatchError, StateDict, load_tensor_file
from tcwm_rl.models.lewm import LeWMModelSize, make_lewm_world_model
from tcwm_rl.models.world_model import LatentWorldModel

# vit_hf's sizes (name, hidden width, attention heads): a state dict does not hold the heads
VIT_SIZES = (("tiny", 192, 3), ("small", 384, 6), ("base", 768, 12), ("large", 1024, 16))
# keys of the reference that hold nothing the forward pass uses (vit_hf builds LeWM's
# encoder without them; a model saved with them still loads)
_UNUSED = re.compile(r"^encoder\.(embeddings\.mask_token|pooler\.)")

Source = tuple[list[str], Callable[..., torch.Tensor]]


def load_lewm_checkpoint(path: str | Path) -> tuple[dict[str, torch.Tensor], dict | None]:
    """Load a reference LeWM checkpoint and its config.

    The checkpoint is a ``.pt`` file, or a folder holding exactly one, with the ``config.json``
    beside it when there is one.

    Args:
        path: the ``.pt`` file or the folder holding it.

    Returns:
        ``(state_dict, config)``: the checkpoint's tensors and its ``config.json`` (None if not).

    Raises:
        FileNotFoundError: if there is no file, or a folder holds not exactly one ``.pt`` file.
        CheckpointMismatchError: if the file does not load or ``config.json`` is not valid JSON.
    """
    path = Path(path)
    if path.is_dir():
        weights = sorted(path.glob("*.pt"))
        if len(weights) != 1:
            raise FileNotFoundError(
                f"checkpoint folder {path}: expected one .pt file (LeWM's weights), found "
                f"{len(weights)}{': ' + ', '.join(w.name for w in weights) if weights else ''}."
            )
        path = weights[0]
    what = "a LeWM weights .pt (stable_worldmodel's save_pretrained)"
    state_dict = {k: v for k, v in load_tensor_file(path, what).items() if torch.is_tensor(v)}
    config_path = path.parent / "config.json"
    if not config_path.is_file():
        return state_dict, None
    try:
        config = json.loads(config_path.read_text())
    except json.JSONDecodeError as err:
        raise CheckpointMismatchError(f"{config_path}: not valid JSON ({err}).") from err
    return state_dict, config


def lewm_model_size(
    state_dict: StateDict, config: Mapping[str, Any] | None = None
) -> tuple[LeWMModelSize, int]:
    """The model size and action block dim of a reference LeWM state dict.

    What a state dict does not hold comes from the checkpoint's ``config`` when given: the
    encoder's and predictor's heads, the predictor's dropout; else the reference's values
    (vit_hf's heads for the width, 64-wide predictor heads, dropout 0.1).

    Args:
        state_dict: the reference LeWM state dict.
        config: the checkpoint's config (its ``config.json``), or None.

    Returns:
        ``(size, action block dim)``.

    Raises:
        CheckpointMismatchError: if the state dict is not a LeWM one or not of a supported layout.
    """
    sd = dict(state_dict)
    need = (
        "encoder.embeddings.cls_token",
        "encoder.embeddings.position_embeddings",
        "encoder.embeddings.patch_embeddings.projection.weight",
        "projector.net.0.weight",
        "predictor.pos_embedding",
        "predictor.transformer.layers.0.attn.to_qkv.weight",
        "predictor.transformer.layers.0.mlp.net.1.weight",
        "action_encoder.patch_embed.weight",
        "action_encoder.embed.0.weight",
    )
    missing = [k for k in need if k not in sd]
    if missing:
        raise CheckpointMismatchError(
            f"not a LeWM state dict: no {', '.join(missing)} "
            f"(found keys like {', '.join(list(sd)[:5])})."
        )
    if any(k.startswith("predictor.transformer.input_proj.") for k in sd):
        raise CheckpointMismatchError(
            "predictor.transformer.input_proj: this LeWM's predictor width differs from its "
            "embedding; only the released layout (hidden_dim == input_dim) converts."
        )
    cfg = config or {}
    pred_cfg, enc_cfg = cfg.get("predictor", {}), cfg.get("encoder", {})
    hf = _hf_layout(sd)
    width = sd["encoder.embeddings.cls_token"].shape[-1]
    patch = sd["encoder.embeddings.patch_embeddings.projection.weight"].shape[-1]
    positions = sd["encoder.embeddings.position_embeddings"].shape[1] - 1
    image_size = enc_cfg.get("image_size", math.isqrt(positions) * patch)
    latent_dim, history = (
        sd["predictor.pos_embedding"].shape[-1],
        sd["predictor.pos_embedding"].shape[1],
    )
    qkv = sd["predictor.transformer.layers.0.attn.to_qkv.weight"]
    head_dim = pred_cfg.get("dim_head", 64)
    smoothed, action_dim = sd["action_encoder.patch_embed.weight"].shape[:2]
    size = LeWMModelSize(
        encoder="vit",
        image_size=image_size,
        latent_dim=latent_dim,
        backbone_dim=width,
        vit_patch=patch,
        vit_depth=_count(sd, hf["layer"]),
        vit_heads=_vit_heads(width, enc_cfg),
        vit_eps=1e-12,
        vit_init="hf",
        pixel_normalization="imagenet",
        projector_dim=sd["projector.net.0.weight"].shape[0],
        predictor_depth=_count(sd, "predictor.transformer.layers."),
        predictor_heads=pred_cfg.get("heads", qkv.shape[0] // 3 // head_dim),
        predictor_head_dim=head_dim,
        predictor_mlp_dim=sd["predictor.transformer.layers.0.mlp.net.1.weight"].shape[0],
        predictor_projector_dim=(
            sd["pred_proj.net.0.weight"].shape[0] if "pred_proj.net.0.weight" in sd else None
        ),
        history=history,
        predictor_input_proj=False,
        predictor_pos_std=1.0,
        predictor_block_norms=True,
        predictor_dropout=pred_cfg.get("dropout", 0.1),
        action_embedder="lewm",
        action_smoothed_dim=smoothed,
        action_mlp_scale=sd["action_encoder.embed.0.weight"].shape[0] // latent_dim,
    )
    return size, action_dim


def from_lewm(
    state_dict: StateDict,
    world_model: LatentWorldModel | None = None,
    *,
    config: Mapping[str, Any] | None = None,
) -> LatentWorldModel:
    """Load a reference ``LeWM.state_dict()`` into a world model and return it.

    Without a ``world_model`` one is built by ``make_lewm_world_model`` from the state dict's
    own sizes and ``config``.

    Args:
        state_dict: the reference ``LeWM.state_dict()``.
        world_model: the model to load into; None: build one (see above).
        config: the checkpoint's config (its ``config.json``), or None.

    Returns:
        The loaded world model.

    Raises:
        CheckpointMismatchError: naming every missing, extra or mis-shaped key (expected vs
            found shape).
    """
    sd = {k: v for k, v in state_dict.items() if torch.is_tensor(v)}
    if world_model is None:
        size, action_dim = lewm_model_size(sd, config)
        world_model = make_lewm_world_model(action_dim, size)
    ours = world_model.state_dict()
    targets = dict(_lewm_targets(world_model, _hf_layout(sd)))
    problems, used = [], set()
    for key, (sources, combine) in targets.items():
        absent = [s for s in sources if s not in sd]
        if absent:
            problems += [f"missing {s} (for {key}, shape {tuple(ours[key].shape)})" for s in absent]
            continue
        used.update(sources)
        value = combine(*(sd[s] for s in sources))
        if value.shape != ours[key].shape:
            found = ", ".join(f"{s} {tuple(sd[s].shape)}" for s in sources)
            problems.append(f"{key}: expected shape {tuple(ours[key].shape)}, found {found}")
    extra = [k for k in sd if k not in used and not _UNUSED.search(k)]
    problems += [f"extra {k} {tuple(sd[k].shape)} (the model has no such part)" for k in extra]
    if problems:
        raise CheckpointMismatchError(
            "the LeWM state dict does not fit the model:\n  " + "\n  ".join(problems)
        )
    world_model.load_state_dict(
        {key: combine(*(sd[s] for s in sources)) for key, (sources, combine) in targets.items()}
    )
    return world_model


# --- the key map ------------------------------------------------------------------------


def _hf_layout(sd: StateDict) -> dict[str, str]:
    """The key names of the HuggingFace ViT in ``sd``: transformers 4 or 5."""
    if any(k.startswith("encoder.encoder.layer.") for k in sd):
        return {
            "layer": "encoder.encoder.layer.",
            "q": "attention.attention.query",
            "k": "attention.attention.key",
            "v": "attention.attention.value",
            "o": "attention.output.dense",
            "fc1": "intermediate.dense",
            "fc2": "output.dense",
        }
    return {
        "layer": "encoder.layers.",
        "q": "attention.q_proj",
        "k": "attention.k_proj",
        "v": "attention.v_proj",
        "o": "attention.o_proj",
        "fc1": "mlp.fc1",
        "fc2": "mlp.fc2",
    }


def _lewm_targets(wm: LatentWorldModel, hf: dict[str, str]) -> Iterator[tuple[str, Source]]:
    """(our key, (reference keys, reference tensors -> ours)) for every entry of ``wm``'s
    state dict."""
    for key in wm.state_dict():
        yield key, _source(key, hf)


def _source(key: str, hf: dict[str, str]) -> Source:
    """The reference keys that make our state dict entry ``key``, and how."""
    same = _same
    if key.startswith("encoder.module.backbone."):
        local = key[len("encoder.module.backbone.") :]
        fixed = {
            "cls": "encoder.embeddings.cls_token",
            "pos": "encoder.embeddings.position_embeddings",
            "patch.weight": "encoder.embeddings.patch_embeddings.projection.weight",
            "patch.bias": "encoder.embeddings.patch_embeddings.projection.bias",
            "norm.weight": "encoder.layernorm.weight",
            "norm.bias": "encoder.layernorm.bias",
        }
        if local in fixed:
            return [fixed[local]], same
        block = re.fullmatch(r"blocks\.(\d+)\.(.+)\.(weight|bias)", local)
        if block:
            i, part, field = block.groups()
            layer = f"{hf['layer']}{i}."
            if part == "attn.qkv":  # ours fused [q; k; v]
                return [f"{layer}{hf[n]}.{field}" for n in "qkv"], _concat
            names = {"norm1": "layernorm_before", "norm2": "layernorm_after"}
            names |= {"attn.proj": hf["o"], "mlp.fc1": hf["fc1"], "mlp.fc2": hf["fc2"]}
            if part in names:
                return [f"{layer}{names[part]}.{field}"], same
    if key.startswith("encoder.module.projector."):
        return ["projector." + key[len("encoder.module.projector.") :]], same
    if key.startswith("dynamics.module."):
        return _predictor_source(key[len("dynamics.module.") :])
    raise CheckpointMismatchError(
        f"{key}: the model has a part LeWM's checkpoints do not (build the world model with "
        "tcwm_rl.convert.lewm_model_size's size, or let from_lewm build it)."
    )


def _predictor_source(local: str) -> Source:
    if local == "pos_embedding":
        return ["predictor.pos_embedding"], _drop_first
    if local.startswith("norm."):
        return ["predictor.transformer." + local], _same
    if local.startswith("projector."):
        return ["pred_proj." + local[len("projector.") :]], _same
    embed = {"smooth.weight": "patch_embed.weight", "smooth.bias": "patch_embed.bias"}
    if local.startswith("action_embed."):
        name = local[len("action_embed.") :]
        if name in embed:  # the kernel-1 Conv1d [out, in, 1] as our Linear [out, in]
            return [f"action_encoder.{embed[name]}"], _drop_last if name.endswith(
                "weight"
            ) else _same
        return ["action_encoder.embed." + name[len("mlp.") :]], _same
    block = re.fullmatch(r"blocks\.(\d+)\.(.+)", local)
    if block:
        i, rest = block.groups()
        layer = f"predictor.transformer.layers.{i}."
        names = {"attn_norm.": "attn.norm.", "qkv.": "attn.to_qkv.", "attn_out.": "attn.to_out."}
        names |= {"mlp.": "mlp.net.", "modulation.": "adaLN_modulation."}
        for ours, theirs in names.items():
            if rest.startswith(ours):
                return [layer + theirs + rest[len(ours) :]], _same
    raise CheckpointMismatchError(
        f"dynamics.module.{local}: the predictor has a part LeWM's does not (build it in LeWM's "
        "layout: predictor_input_proj false, predictor_block_norms true, action_embedder lewm)."
    )


def _count(sd: StateDict, prefix: str) -> int:
    """How many numbered layers ``<prefix><i>.`` ``sd`` has."""
    return len({k[len(prefix) :].split(".")[0] for k in sd if k.startswith(prefix)})


def _vit_heads(width: int, enc_cfg: Mapping[str, Any]) -> int:
    """The encoder's heads: its config's ``num_attention_heads`` or ``size``, else vit_hf's
    size of that width."""
    if "num_attention_heads" in enc_cfg:
        return int(enc_cfg["num_attention_heads"])
    for name, hidden, heads in VIT_SIZES:
        if enc_cfg.get("size", name) == name and hidden == width:
            return heads
    raise CheckpointMismatchError(
        f"encoder width {width} (size {enc_cfg.get('size')!r}) is none of vit_hf's sizes "
        f"{[(n, w) for n, w, _ in VIT_SIZES]}: give the checkpoint's config.json with "
        "encoder.num_attention_heads."
    )


def _same(x: torch.Tensor) -> torch.Tensor:
    return x


def _concat(*parts: torch.Tensor) -> torch.Tensor:
    return torch.cat(parts, dim=0)


def _drop_first(x: torch.Tensor) -> torch.Tensor:
    return x[0] if x.dim() == 3 else x


def _drop_last(x: torch.Tensor) -> torch.Tensor:
    return x[..., 0] if x.dim() == 3 else x
