"""configs/lewm and configs/tcwm: every group file's values reach the composed config, the
per-env settings apply at their scale only, the command line wins over them, and the paper
scale builds LeWM's released predictor."""

from pathlib import Path

import pytest
import yaml
from omegaconf import OmegaConf
from torch import nn

from tcwm_rl.envs import GOAL_ENVS
from tcwm_rl.models import make_lewm_world_model
from tcwm_rl.recipes.config import ConfigError, compose_config, config_dir
from tcwm_rl.recipes.goal import lewm_model_size

LEWM = "lewm"


def leaves(tree: dict, prefix: str = "") -> dict[str, object]:
    out: dict[str, object] = {}
    for key, value in tree.items():
        if isinstance(value, dict):
            out.update(leaves(value, f"{prefix}{key}."))
        else:
            out[f"{prefix}{key}"] = value
    return out


def group_files() -> list[tuple[str, list[str], Path]]:
    """(recipe, the overrides that select the file, the file) for every group file."""
    cases = []
    for recipe in ("lewm", "tcwm"):
        for path in sorted(config_dir(recipe).glob("*/*.yaml")):
            group, option = path.parent.name, path.stem
            if group == "env_model":
                env, model = option.rsplit("_", 1)
                overrides = [f"env={env}", f"model={model}"]
            else:
                overrides = [f"{group}={option}"]
            cases.append((recipe, overrides, path))
    return cases


@pytest.mark.parametrize(
    "recipe,overrides,path", group_files(), ids=lambda c: c.stem if isinstance(c, Path) else None
)
def test_every_group_file_value_reaches_the_config(recipe, overrides, path):
    # a scale's file (paper: optim.lr, train.steps) is not overwritten by config.yaml's values
    cfg = compose_config(recipe, overrides=overrides)
    for key, value in leaves(yaml.safe_load(path.read_text())).items():
        assert OmegaConf.select(cfg, key) == value, f"{path.name}: {key}"


def test_lewm_env_options_are_the_goal_envs():
    assert sorted(p.stem for p in (config_dir(LEWM) / "env").glob("*.yaml")) == sorted(GOAL_ENVS)
    for env in GOAL_ENVS:
        assert compose_config(LEWM, overrides=[f"env={env}"]).env == env


def test_per_env_settings_apply_at_their_scale_only_and_the_command_line_wins():
    pusht = compose_config(LEWM, overrides=["env=pusht"])
    assert pusht.loss.sigreg_weight == 1.0 and pusht.model.predictor_depth == 4
    paper = compose_config(LEWM, overrides=["env=pusht", "model=paper"])
    assert paper.loss.sigreg_weight == 0.09 and paper.model.predictor_depth == 6
    assert paper.dataset.episodes == compose_config(LEWM, overrides=["env=cube"]).dataset.episodes
    mine = compose_config(LEWM, overrides=["env=pusht", "loss.sigreg_weight=0.3", "train.steps=7"])
    assert mine.loss.sigreg_weight == 0.3 and mine.train.steps == 7
    assert mine.model.predictor_depth == 4


def test_unknown_env_lists_the_goal_envs():
    with pytest.raises(ConfigError, match=r"(?s)nowhere.*env: cube, pusht, reacher, tworoom"):
        compose_config(LEWM, overrides=["env=nowhere"])


def test_paper_scale_builds_lewms_released_predictor():
    size = lewm_model_size(compose_config(LEWM, overrides=["model=paper"]))
    predictor = make_lewm_world_model(10, size).dynamics.module
    block = predictor.blocks[0]
    assert len(predictor.blocks) == 6 and block.mlp[1].out_features == 2048
    # LeWM's layout: a LayerNorm opening each sublayer, dropout 0.1, no input Linear
    assert isinstance(block.mlp[0], nn.LayerNorm) and isinstance(block.attn_norm, nn.LayerNorm)
    assert block.dropout == 0.1 and isinstance(predictor.input_proj, nn.Identity)
    head = predictor.projector.net  # LeWM's pred_proj: Linear -> BatchNorm1d -> GELU -> Linear
    assert head[0].out_features == 2048 and isinstance(head[1], nn.BatchNorm1d)
    cpu = make_lewm_world_model(10, lewm_model_size(compose_config(LEWM))).dynamics.module
    assert isinstance(cpu.projector, nn.Linear)
