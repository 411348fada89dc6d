"""``eval_only=true checkpoint=<official TD-MPC2 .pt>``: the recipe evaluates the reference's
weights with our planner (a state dict of the official layout written in the test: no
download here)."""

import json

import pytest
import torch

from tcwm_rl.convert import CheckpointMismatchError, to_tdmpc2
from tcwm_rl.models.tdmpc import make_tdmpc_world_model
from tcwm_rl.recipes import tdmpc
from tcwm_rl.recipes.config import compose_config


def official_checkpoint(path, cfg, obs_dim=3, action_dim=1, **size_changes):
    """A ``TDMPC2.save``-style file ``{"model": state_dict}`` for Pendulum-v1's dims."""
    size = tdmpc.tdmpc_model_size(cfg)
    size = type(size)(**{**size.__dict__, **size_changes})
    torch.manual_seed(5)
    wm = make_tdmpc_world_model("observation", [obs_dim], action_dim, size)
    for p in wm.parameters():
        p.data.add_(0.1 * torch.randn_like(p))
    torch.save({"model": to_tdmpc2(wm)}, path)
    return wm


def test_eval_only_evaluates_an_official_checkpoint(tmp_path, tdmpc_tiny):
    out = tmp_path / "eval"
    overrides = [*tdmpc_tiny, "train.eval_episodes=2", f"output_dir={out}", "eval_only=true"]
    cfg = compose_config(tdmpc.CONFIG_DIR, overrides=overrides)
    source = official_checkpoint(tmp_path / "pendulum.pt", cfg)
    cfg = compose_config(
        tdmpc.CONFIG_DIR, overrides=[*overrides, f"checkpoint={tmp_path / 'pendulum.pt'}"]
    )
    loop = tdmpc.build(cfg)
    tdmpc.load_reference_checkpoint(loop.updater.loss, cfg.checkpoint)
    for (name, ours), theirs in zip(
        loop.updater.loss.world_model.state_dict().items(),
        source.state_dict().values(),
        strict=True,
    ):
        torch.testing.assert_close(ours, theirs, msg=name)
    report = tdmpc.train_or_evaluate(cfg)
    assert report["checkpoint"] == str(tmp_path / "pendulum.pt") and report["episodes"] == 2
    assert len(report["planner"]["returns"]) == 2 and len(report["random"]["returns"]) == 2
    written = json.loads((out / "eval_checkpoint.json").read_text())
    assert written["planner"]["returns"] == report["planner"]["returns"]
    assert not list(out.glob("checkpoint-*"))  # evaluating writes no checkpoint of ours


def test_a_checkpoint_of_another_size_or_dim_names_the_key(tmp_path, tdmpc_tiny):
    base = [*tdmpc_tiny, f"output_dir={tmp_path / 'eval'}", "eval_only=true"]
    cfg = compose_config(tdmpc.CONFIG_DIR, overrides=base)
    official_checkpoint(tmp_path / "wide.pt", cfg, mlp_dim=48)
    official_checkpoint(tmp_path / "walker.pt", cfg, obs_dim=24, action_dim=6)
    loop = tdmpc.build(cfg)
    with pytest.raises(
        CheckpointMismatchError,
        match=r"_dynamics\.0\.weight: expected shape \(32, 17\), found \(48, 17\)",
    ):
        tdmpc.load_reference_checkpoint(loop.updater.loss, tmp_path / "wide.pt")
    with pytest.raises(
        CheckpointMismatchError,
        match=r"_encoder\.state\.0\.weight: expected shape \(32, 3\), found \(32, 24\)",
    ):
        tdmpc.load_reference_checkpoint(loop.updater.loss, tmp_path / "walker.pt")


def test_checkpoint_needs_eval_only_and_an_existing_file(tmp_path, tdmpc_tiny):
    base = [*tdmpc_tiny, f"output_dir={tmp_path}"]
    with pytest.raises(ValueError, match="add eval_only=true"):
        tdmpc.train_or_evaluate(
            compose_config(tdmpc.CONFIG_DIR, overrides=[*base, f"checkpoint={tmp_path}/a.pt"])
        )
    missing = [*base, "eval_only=true", f"checkpoint={tmp_path}/a.pt"]
    with pytest.raises(FileNotFoundError, match="no such file"):
        tdmpc.train_or_evaluate(compose_config(tdmpc.CONFIG_DIR, overrides=missing))
