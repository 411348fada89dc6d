"""recipes/lewm.py and recipes/evaluate.py end to end at a tiny scale: collect, train,
resume, evaluate, and the errors a user meets first."""

import json
import sys
from pathlib import Path

import pytest
from omegaconf import OmegaConf

from tcwm_rl.config import ConfigError, compose_config
from tcwm_rl.data import DatasetError, load_dataset
from tcwm_rl.goal_recipe import (
    block_dim,
    build_goal_planner,
    build_world_model,
    prepare_dataset,
)
from tcwm_rl.loops import CheckpointError, load_checkpoint

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "recipes"))
import evaluate  # noqa: E402
import lewm  # noqa: E402

TINY = [
    "num_threads=1",
    "progress=false",
    "model.image_size=32",
    "model.latent_dim=16",
    "model.backbone_dim=32",
    "model.conv_channels=4",
    "model.projector_dim=32",
    "model.predictor_heads=2",
    "model.predictor_head_dim=8",
    "model.predictor_mlp_dim=32",
    "batch_size=8",
    "dataset.episodes=10",
    "dataset.episode_steps=8",
    "train.lr_schedule=constant",  # not TwoRoom's benchmarked cosine warm-up (env_model/)
    "train.warmup_steps=0",
    "loss.num_projections=64",
    "train.log_every=5",
    "train.checkpoint_every=10",
    "planner.num_samples=32",
    "planner.num_elites=4",
    "planner.iterations=2",
    "eval.episodes=4",
    "eval.num_envs=2",
    "eval.videos=1",
]

TCWM_TINY = [
    "num_threads=1",
    "progress=false",
    "frozen.input_size=32",
    "model.image_size=32",
    "model.latent_dim=16",
    "model.aligned_dim=4",
    "model.proprio_embed_dim=8",
    "model.predictor_heads=2",
    "model.predictor_head_dim=8",
    "model.predictor_mlp_dim=32",
    "model.proprio_head_dim=16",
    "batch_size=8",
    "dataset.episodes=10",
    "dataset.episode_steps=8",
    "train.steps=6",
    "train.log_every=3",
    "planner.num_samples=32",
    "planner.num_elites=4",
    "planner.iterations=2",
    "cost.proprio_weight=1.0",
    "eval.episodes=2",
    "eval.num_envs=2",
    "eval.videos=0",
]


def tiny_cfg(tmp_path: Path, *extra: str):
    overrides = [*TINY, f"dataset.path={tmp_path / 'data'}", f"output_dir={tmp_path / 'run'}"]
    return compose_config(lewm.CONFIG_DIR, overrides=[*overrides, *extra])


def test_lewm_collects_trains_resumes_and_evaluates(tmp_path):
    report = lewm.run(tiny_cfg(tmp_path, "train.steps=10", "loss.rollout_weight=0.5"))
    run = tmp_path / "run"
    for name in ("config.yaml", "checkpoint.pt", "eval.json", "summary.png"):
        assert (run / name).is_file(), name
    logged = run / "logs" / "scalars" / "train"
    assert (logged / "rollout_mse.csv").is_file()  # loss.rollout_weight reached the loss
    assert list((run / "videos").glob("*.gif"))
    assert (tmp_path / "data" / "meta.json").is_file()  # collected on the way
    saved = json.loads((run / "eval.json").read_text())
    assert saved["planner"]["episodes"] == saved["random"]["episodes"] == 4
    assert 0.0 <= report["planner"]["success_rate"] <= 1.0
    assert saved["planner"]["median_plan_s"] > 0

    first = load_checkpoint(run / "checkpoint.pt", {"recipe": "lewm"})
    lewm.run(tiny_cfg(tmp_path, "train.steps=20", "loss.rollout_weight=0.5", "resume=true"))
    resumed = load_checkpoint(run / "checkpoint.pt", {"recipe": "lewm"})
    assert first["num_updates"] == 10 and resumed["num_updates"] == 20

    again = evaluate.run([f"run={run}", f"out={tmp_path / 'eval'}", "eval.episodes=2"])
    assert again["planner"]["episodes"] == 2
    assert (tmp_path / "eval" / "eval.json").is_file()


def test_resume_without_a_checkpoint_fails_before_writing(tmp_path):
    with pytest.raises(FileNotFoundError, match="resume=true"):
        lewm.run(tiny_cfg(tmp_path, "resume=true"))
    assert not (tmp_path / "run").exists()


def test_dataset_of_another_env_or_size_is_refused(tmp_path):
    prepare_dataset(tiny_cfg(tmp_path))
    with pytest.raises(DatasetError, match="image_size=32.*image_size=64"):
        prepare_dataset(tiny_cfg(tmp_path, "model.image_size=64"))


def test_evaluate_errors_name_what_is_wrong(tmp_path):
    with pytest.raises(ConfigError, match="run="):
        evaluate.run(["eval.episodes=2"])
    with pytest.raises(ConfigError, match="config.yaml"):
        evaluate.run([f"run={tmp_path}"])
    lewm.run(tiny_cfg(tmp_path, "train.steps=2", "eval.episodes=1"))
    with pytest.raises(ConfigError, match="planner.nope"):
        evaluate.run([f"run={tmp_path / 'run'}", "planner.nope=3"])
    (tmp_path / "run" / "checkpoint.pt").unlink()
    with pytest.raises(CheckpointError, match="no checkpoint"):
        evaluate.run([f"run={tmp_path / 'run'}"])


def test_evaluate_draws_tasks_from_another_dataset_and_reads_older_run_folders(tmp_path):
    lewm.run(tiny_cfg(tmp_path, "train.steps=2", "eval.episodes=1"))
    other = tmp_path / "other"
    prepare_dataset(tiny_cfg(tmp_path, f"dataset.path={other}", "dataset.seed=1"))
    # a run folder written before eval.tasks_dataset existed still loads (key defaulted)
    config = tmp_path / "run" / "config.yaml"
    saved = OmegaConf.load(config)
    del saved.eval["tasks_dataset"]
    OmegaConf.save(saved, config)
    out = tmp_path / "eval"
    args = [f"run={tmp_path / 'run'}", f"out={out}", "eval.episodes=2", "eval.num_envs=2"]
    evaluate.run([*args, f"eval.tasks_dataset={other}"])
    starts = [
        r["start_state"] for r in json.loads((out / "eval.json").read_text())["tasks"]["planner"]
    ]
    states = {tuple(s) for s in load_dataset(other).steps["state"].tolist()}
    own = {tuple(s) for s in load_dataset(tmp_path / "data").steps["state"].tolist()}
    assert all(tuple(s) in states and tuple(s) not in own for s in starts)
    bigger = tmp_path / "bigger"
    prepare_dataset(tiny_cfg(tmp_path, f"dataset.path={bigger}", "model.image_size=64"))
    with pytest.raises(DatasetError, match="image_size"):
        evaluate.run([*args, f"eval.tasks_dataset={bigger}"])


@pytest.mark.parametrize("every_step", [False, True])
def test_cost_every_step_reaches_the_planner(tmp_path, every_step):
    cfg = tiny_cfg(tmp_path, f"cost.every_step={every_step}")
    dataset = prepare_dataset(cfg)
    planner = build_goal_planner(cfg, build_world_model(cfg, dataset), block_dim(dataset))
    assert planner.cost.every_step is every_step


def test_unknown_env_is_refused_at_start(tmp_path):
    with pytest.raises((ValueError, DatasetError), match="tworoom"):
        lewm.run(tiny_cfg(tmp_path, "env=nowhere"))


def test_tcwm_recipe_trains_on_cached_embeddings_and_evaluate_reloads_it(tmp_path):
    import tcwm

    tiny = [
        *TCWM_TINY,
        f"dataset.path={tmp_path / 'data'}",
        f"output_dir={tmp_path / 'run'}",
    ]
    report = tcwm.run(compose_config(tcwm.CONFIG_DIR, overrides=tiny))
    assert report["planner"]["episodes"] == 2 and report["train_updates"] == 6
    assert list((tmp_path / "data" / "embeddings").iterdir())  # the frozen embeddings' cache
    history = json.loads((tmp_path / "run" / "eval.json").read_text())["final_train"]
    assert {"loss_dyn_z", "loss_dyn_s", "loss_align", "loss_rec"} <= set(history)
    again = evaluate.run([f"run={tmp_path / 'run'}", f"out={tmp_path / 'eval'}", "eval.episodes=2"])
    assert again["planner"]["episodes"] == 2
