"""The encoder of a finished ``recipes/lewm.py`` run (its newest ``checkpoint-<n>/`` and its
``config.yaml``) as a ``FrozenEncoder``: the ``lewm`` frozen backend."""

from __future__ import annotations

from pathlib import Path

from omegaconf import OmegaConf

from tcwm_rl.models.lewm import LeWMModelSize, make_lewm_world_model
from tcwm_rl.modules.frozen.base import (
    WEIGHTS_CONFIG_KEY,
    FrozenEncoder,
    load_checked,
    require_weights_file,
)
from tcwm_rl.utils import CheckpointError, find_checkpoint, load_checkpoint

# LeWM checkpoints: JEPALoss state dict; the predictor's first action layer gives action_dim.
LEWM_PREFIX = "world_model."
LEWM_ACTION_KEY = "dynamics.module.action_embed.0.weight"


def make_lewm_encoder(
    output: str = "pooled", input_size: int | None = None, weights_path: Path | None = None
) -> FrozenEncoder:
    """The ``ImageEncoder`` of a LeWM run, frozen.

    Pooled only (one vector per frame, the projector's output), at the run's image size.

    Args:
        output: must be ``"pooled"``.
        input_size: None or the run's image size.
        weights_path: the LeWM run's folder (or its checkpoint folder).

    Returns:
        The frozen encoder; its ``weights_path`` is the checkpoint's ``manifest.json``, new at
        every save: what the embedding cache keys on.

    Raises:
        ValueError: if ``output`` is not ``"pooled"``, ``input_size`` is not the run's image
            size, or the checkpoint holds no LeWM world model.
        FileNotFoundError: if ``weights_path`` is None or holds no checkpoint, or its
            ``config.yaml`` is missing.
    """
    if output != "pooled":
        raise ValueError(
            "lewm backend: the LeWM encoder gives one vector per frame (its projector output), "
            "so output='grid' is not available; use output='pooled'."
        )
    what = "a recipes/lewm.py run folder (its checkpoint-<n>/ and config.yaml)"
    if weights_path is None:
        require_weights_file(weights_path, what)  # raises, naming the config key
    try:
        path = find_checkpoint(weights_path)
    except CheckpointError as err:
        raise FileNotFoundError(
            f"weights_path {weights_path} holds no checkpoint; expected {what} there (config "
            f"key {WEIGHTS_CONFIG_KEY})."
        ) from err
    config_path = path.parent / "config.yaml"
    if not config_path.is_file():
        raise FileNotFoundError(
            f"lewm backend: {config_path} is missing; weights_path must be {what}."
        )
    model_cfg = OmegaConf.to_container(OmegaConf.load(config_path).model)
    size = LeWMModelSize(**{k: v for k, v in model_cfg.items() if k != "name"})
    if input_size not in (None, size.image_size):
        raise ValueError(
            f"lewm backend: the encoder of {path} takes {size.image_size} px frames; leave "
            f"input_size unset or set it to {size.image_size} (got {input_size})."
        )
    loss_state = load_checkpoint(path, {})["updater"]["loss"]
    weights = {k[len(LEWM_PREFIX) :]: v for k, v in loss_state.items() if k.startswith(LEWM_PREFIX)}
    if LEWM_ACTION_KEY not in weights:
        raise ValueError(
            f"lewm backend: {path} holds no LeWM world model ({LEWM_ACTION_KEY} missing)."
        )
    world_model = make_lewm_world_model(weights[LEWM_ACTION_KEY].shape[-1], size)
    load_checked(world_model, weights, path)
    return FrozenEncoder(
        world_model.encoder.module,
        backend="lewm",
        output="pooled",
        input_size=size.image_size,
        out_shape=(size.latent_dim,),
        weights_path=path / "manifest.json",
    )
