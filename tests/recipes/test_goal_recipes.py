"""recipes/lewm.py and recipes/evaluate.py end to end at a tiny scale: collect, train,
resume, evaluate, and the errors a user meets first."""

import json
import shutil

import pytest
from omegaconf import OmegaConf

from tcwm_rl.data import DatasetError, load_dataset
from tcwm_rl.loops import CheckpointError, find_checkpoint, load_checkpoint
from tcwm_rl.recipes import evaluate, lewm, tcwm
from tcwm_rl.recipes.config import ConfigError, compose_config
from tcwm_rl.recipes.goal import (
    block_dim,
    build_goal_planner,
    build_world_model,
    prepare_dataset,
)
from tcwm_rl.utils.checkpoint import list_checkpoints


def test_lewm_collects_trains_resumes_and_evaluates(tmp_path, lewm_cfg):
    report = lewm.run(lewm_cfg("train.steps=10", "loss.rollout_weight=0.5"))
    run = tmp_path / "run"
    for name in ("config.yaml", "eval.json", "summary.png"):
        assert (run / name).is_file(), name
    assert find_checkpoint(run).is_dir()
    logged = run / "logs" / "scalars" / "train"
    assert (logged / "rollout_mse.csv").is_file()  # loss.rollout_weight reached the loss
    assert list((run / "videos").glob("*.gif"))
    assert (tmp_path / "data" / "meta.json").is_file()  # collected on the way
    saved = json.loads((run / "eval.json").read_text())
    assert saved["planner"]["episodes"] == saved["random"]["episodes"] == 4
    assert 0.0 <= report["planner"]["success_rate"] <= 1.0
    assert saved["planner"]["median_plan_s"] > 0

    first = load_checkpoint(run, {"recipe": "lewm"})
    lewm.run(lewm_cfg("train.steps=20", "loss.rollout_weight=0.5", "resume=true"))
    resumed = load_checkpoint(run, {"recipe": "lewm"})
    assert first["updater"]["num_updates"] == 10 and resumed["updater"]["num_updates"] == 20
    # resumed once more, the finished and evaluated run is left as it is
    done = [p.name for p in list_checkpoints(run)], (run / "eval.json").read_bytes()
    report = lewm.run(lewm_cfg("train.steps=20", "loss.rollout_weight=0.5", "resume=true"))
    assert report == json.loads(done[1])
    assert ([p.name for p in list_checkpoints(run)], (run / "eval.json").read_bytes()) == done

    again = evaluate.run([f"run={run}", f"out={tmp_path / 'eval'}", "eval.episodes=2"])
    assert again["planner"]["episodes"] == 2
    assert (tmp_path / "eval" / "eval.json").is_file()


def test_resume_without_a_checkpoint_fails_before_writing(tmp_path, lewm_cfg):
    with pytest.raises(FileNotFoundError, match="resume=true"):
        lewm.run(lewm_cfg("resume=true"))
    assert not (tmp_path / "run").exists()


def test_dataset_of_another_env_or_size_is_refused(tmp_path, lewm_cfg):
    prepare_dataset(lewm_cfg())
    with pytest.raises(DatasetError, match="image_size=32.*image_size=64"):
        prepare_dataset(lewm_cfg("model.image_size=64"))


def test_env_options_are_recorded_with_the_dataset_and_must_match(tmp_path, lewm_cfg):
    dataset = prepare_dataset(lewm_cfg("+env_options.success_radius=0.08"))
    assert dataset.meta.extra["env_options"] == {"success_radius": 0.08}
    with pytest.raises(DatasetError, match=r"recorded with env_options=\{'success_radius': 0.08\}"):
        prepare_dataset(lewm_cfg())  # the env's defaults: not what the dataset was recorded in


@pytest.mark.parametrize(
    ("env", "options"),
    [
        ("pusht", {"max_delta": 100.0, "reference_frames": True}),
        ("reacher", {"action_repeat": 2, "reference_frames": True}),
        ("cube", {"reference_frames": True}),
        ("tworoom", {}),  # the reference's arena is another one (docs/lewm.md, "Env parity")
    ],
)
def test_paper_scale_uses_the_reference_envs_options(env, options):
    assert (
        dict(compose_config("lewm", overrides=[f"env={env}", "model=paper"]).env_options) == options
    )
    assert dict(compose_config("lewm", overrides=[f"env={env}"]).env_options) == {}


def test_evaluate_errors_name_what_is_wrong(tmp_path, lewm_cfg):
    with pytest.raises(ConfigError, match="run="):
        evaluate.run(["eval.episodes=2"])
    with pytest.raises(ConfigError, match="config.yaml"):
        evaluate.run([f"run={tmp_path}"])
    lewm.run(lewm_cfg("train.steps=2", "eval.episodes=1"))
    with pytest.raises(ConfigError, match="planner.nope"):
        evaluate.run([f"run={tmp_path / 'run'}", "planner.nope=3"])
    for checkpoint in list_checkpoints(tmp_path / "run"):  # train.keep_checkpoints of them
        shutil.rmtree(checkpoint)
    with pytest.raises(CheckpointError, match="no checkpoint"):
        evaluate.run([f"run={tmp_path / 'run'}"])


def test_evaluate_draws_tasks_from_another_dataset_and_reads_older_run_folders(tmp_path, lewm_cfg):
    lewm.run(lewm_cfg("train.steps=2", "eval.episodes=1"))
    other = tmp_path / "other"
    prepare_dataset(lewm_cfg(f"dataset.path={other}", "dataset.seed=1"))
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
    prepare_dataset(lewm_cfg(f"dataset.path={bigger}", "model.image_size=64"))
    with pytest.raises(DatasetError, match="image_size"):
        evaluate.run([*args, f"eval.tasks_dataset={bigger}"])


@pytest.mark.parametrize("every_step", [False, True])
def test_cost_every_step_reaches_the_planner(tmp_path, every_step, lewm_cfg):
    cfg = lewm_cfg(f"cost.every_step={every_step}")
    dataset = prepare_dataset(cfg)
    planner = build_goal_planner(cfg, build_world_model(cfg, dataset), block_dim(dataset))
    assert planner.cost.every_step is every_step


def test_unknown_env_is_refused_at_start(tmp_path, lewm_cfg):
    with pytest.raises((ValueError, DatasetError), match="tworoom"):
        lewm.run(lewm_cfg("env=nowhere"))


def test_tcwm_recipe_trains_on_cached_embeddings_and_evaluate_reloads_it(tmp_path, tcwm_tiny):

    tiny = [
        *tcwm_tiny,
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
