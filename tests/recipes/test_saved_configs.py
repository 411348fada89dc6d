"""Run folders saved before a key existed still load: their ``config.yaml`` lacks the key and
the recipe reads its default (``env_workers``, ``compile``, ``train.check_every``; the goal
recipes' ``dataset.on_device``)."""

from omegaconf import DictConfig, OmegaConf

from tcwm_rl.recipes import tdmpc
from tcwm_rl.recipes.config import compose_config
from tcwm_rl.recipes.goal import build_world_model, offline_loop_config, prepare_dataset
from tcwm_rl.recipes.validation import validate_config


def _without(cfg: DictConfig, keys: tuple[str, ...]) -> DictConfig:
    """``cfg`` as a run saved before ``keys`` existed wrote it."""
    cfg = cfg.copy()
    OmegaConf.set_struct(cfg, False)
    OmegaConf.set_readonly(cfg, False)
    for key in keys:
        parent, _, leaf = key.rpartition(".")
        (OmegaConf.select(cfg, parent) if parent else cfg).pop(leaf)
    return cfg


def test_a_tdmpc_run_saved_before_the_keys_builds(tdmpc_tiny, tmp_path):
    cfg = compose_config(tdmpc.CONFIG_DIR, overrides=[*tdmpc_tiny, f"output_dir={tmp_path}"])
    old = _without(cfg, ("env_workers", "compile", "train.check_every"))
    validate_config(old, "tdmpc")
    loop = tdmpc.build(old)
    assert loop.meta["env_workers"] == 1 and loop.updater.check_every == 1
    assert loop.updater.loss.world_model.encoder.module._compiled_call_impl is None


def test_a_goal_run_saved_before_the_keys_builds(lewm_cfg):
    old = _without(lewm_cfg(), ("compile", "train.check_every", "dataset.on_device"))
    validate_config(old, "lewm")
    assert offline_loop_config(old).check_every == 1
    world_model = build_world_model(old, prepare_dataset(old))
    assert world_model.encoder.module._compiled_call_impl is None
