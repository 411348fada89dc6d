"""LeWM's reference protocol through the recipes: ``model=paper`` selects it (z-scored actions,
unclamped plans, receding horizon 5 from one frame, tasks from the dataset's rows), the action
statistics travel in the checkpoint, and ``tcwm-evaluate`` plans with the same ones."""

import functools

import pytest
import torch
from omegaconf import OmegaConf
from torchrl.checkpoint import Checkpoint

from tcwm_rl.data import ActionNormalizer, make_window_buffer
from tcwm_rl.loops import CheckpointError, find_checkpoint
from tcwm_rl.recipes import evaluate, lewm
from tcwm_rl.recipes.config import ConfigError, compose_config
from tcwm_rl.recipes.goal import (
    block_dim,
    build_goal_planner,
    build_world_model,
    normalizer_from_meta,
    prepare_dataset,
)


def test_paper_scale_is_the_reference_protocol_and_cpu_keeps_ours():
    paper = compose_config("lewm", overrides=["model=paper"])
    assert paper.dataset.normalize_actions and not paper.planner.clamp_actions
    e = paper.eval
    assert (e.task_source, e.seed, e.receding_horizon, e.history) == ("dataset", 42, 5, 1)
    cpu = compose_config("lewm")
    assert not cpu.dataset.normalize_actions and cpu.planner.get("clamp_actions", True)
    e = cpu.eval
    assert (e.task_source, e.receding_horizon, e.history) == ("heldout", 1, None)
    tcwm = compose_config("tcwm", overrides=["model=paper"])
    assert "normalize_actions" not in tcwm.dataset  # TC-WM trains on raw actions
    assert (tcwm.eval.task_source, tcwm.eval.receding_horizon, tcwm.eval.history) == (
        "dataset",
        5,
        1,
    )


@pytest.fixture
def tiny_cfg(lewm_cfg):
    """``lewm_cfg`` with 2 updates and 2 evaluation episodes in 2 envs, no videos."""
    quick = ("train.steps=2", "eval.episodes=2", "eval.num_envs=2", "eval.videos=0")
    return functools.partial(lewm_cfg, *quick)


def test_clamped_z_scored_plans_stay_within_the_envs_bounds(tiny_cfg):
    cfg = tiny_cfg("planner.clamp_actions=true")
    dataset = prepare_dataset(cfg)
    normalizer = ActionNormalizer(torch.tensor([0.5, -0.5]), torch.tensor([0.25, 2.0]), 5)
    planner = build_goal_planner(
        cfg, build_world_model(cfg, dataset), block_dim(dataset), normalizer
    )
    low = torch.tensor(planner.config.action_low)
    high = torch.tensor(planner.config.action_high)
    assert torch.allclose(normalizer.denormalize(low), -torch.ones(10))
    assert torch.allclose(normalizer.denormalize(high), torch.ones(10))


def test_z_scored_run_keeps_its_statistics_and_evaluates_with_them(tmp_path, tiny_cfg, monkeypatch):
    transforms = []

    def window_buffer(*args, **kwargs):  # the training windows' transform, recorded
        transforms.append(args[3] if len(args) > 3 else kwargs.get("transform"))
        return make_window_buffer(*args, **kwargs)

    monkeypatch.setattr(lewm, "make_window_buffer", window_buffer)
    reference = (
        "dataset.normalize_actions=true",
        "planner.clamp_actions=false",
        "eval.task_source=dataset",
        "eval.receding_horizon=5",
        "eval.history=1",
    )
    cfg = tiny_cfg(*reference)
    report = lewm.run(cfg)
    run = tmp_path / "run"
    expected = ActionNormalizer.fit(prepare_dataset(cfg).steps["action"], 5)
    (trained_with,) = transforms  # the predictor trained on z-scored action blocks
    assert torch.equal(trained_with.mean, expected.mean)
    saved = normalizer_from_meta(Checkpoint.manifest(find_checkpoint(run))["metadata"]["meta"])
    assert torch.equal(saved.mean, expected.mean) and torch.equal(saved.std, expected.std)
    assert report["protocol"] == {
        "task_source": "dataset",
        "receding_horizon": 5,
        "history": 1,
        "normalized_actions": True,
    }
    assert report["planner"]["solves_per_episode"] == 2  # budget 50: 10 blocks, 5 per solve

    lewm.run(tiny_cfg(*reference, "train.steps=4", "resume=true"))  # the same statistics
    assert len(transforms) == 2 and torch.equal(transforms[1].std, expected.std)
    with pytest.raises(CheckpointError, match="action_normalizer=None"):
        lewm.run(tiny_cfg("train.steps=6", "resume=true"))  # raw actions on a z-scored run

    run_cfg = evaluate.load_run_config(run, [])
    loaded = evaluate.load_action_normalizer(run_cfg, run)
    assert torch.equal(loaded.mean, expected.mean) and torch.equal(loaded.std, expected.std)
    again = evaluate.run([f"run={run}", f"out={tmp_path / 'eval'}"])
    assert again["protocol"]["normalized_actions"] and again["planner"]["solves_per_episode"] == 2
    with pytest.raises(ConfigError, match="trained on z-scored actions"):
        evaluate.run([f"run={run}", "dataset.normalize_actions=false"])


def test_a_run_from_before_the_option_evaluates_on_raw_actions(tmp_path):
    saved = OmegaConf.to_container(compose_config("lewm", overrides=["model=paper"]))
    del saved["dataset"]["normalize_actions"]
    (tmp_path / "config.yaml").write_text(OmegaConf.to_yaml(saved))
    assert evaluate.load_run_config(tmp_path, []).dataset.normalize_actions is False
    overridden = evaluate.load_run_config(tmp_path, ["dataset.normalize_actions=true"])
    assert overridden.dataset.normalize_actions is True


@pytest.mark.parametrize(
    ("override", "message"),
    [
        ("eval.task_source=replay", "eval.task_source must be one of"),
        ("eval.history=4", "exceeds the model's window"),
        ("eval.receding_horizon=6", "receding_horizon must be in"),
    ],
)
def test_a_bad_protocol_fails_before_anything_is_written(tmp_path, tiny_cfg, override, message):
    with pytest.raises(ConfigError, match=message):
        lewm.run(tiny_cfg(override))
    assert not (tmp_path / "run").exists() and not (tmp_path / "data").exists()
