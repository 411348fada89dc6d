"""Multi-task training in the TD-MPC recipe (``env=[...]``, ``env=mw/mt10``): a task-conditioned
model with each task's action mask and discount, one buffer drawn evenly from the tasks,
evaluations per task, and named errors for what a multi-task run cannot take."""

import pytest
import torch
from omegaconf import OmegaConf

from tcwm_rl.data import PrioritizedTrajectorySampler, TaskBalancedSliceSampler
from tcwm_rl.recipes import tdmpc
from tcwm_rl.recipes.config import compose_config
from tcwm_rl.recipes.validation import ConfigError
from tcwm_rl.utils import CheckpointError

pytest.importorskip("dm_control")
# reacher: action 2, 125 agent steps an episode; Pendulum: action 1, 25 (at action repeat 8)
TASKS = ["dmc/reacher-easy", "Pendulum-v1"]
ENV = f"env=[{','.join(TASKS)}]"


def config(tdmpc_tiny, tmp_path, *extra):
    overrides = [*tdmpc_tiny, ENV, "task_dim=8", f"output_dir={tmp_path / 'run'}", *extra]
    return compose_config(tdmpc.CONFIG_DIR, overrides=overrides)


def test_a_multitask_run_trains_one_task_conditioned_model_and_evaluates_each_task(
    tdmpc_tiny, tmp_path
):
    cfg = config(tdmpc_tiny, tmp_path, "action_repeat=8", "steps=300", "train.eval_every=300")
    loop = tdmpc.build(cfg)
    wm, loss = loop.updater.loss.world_model, loop.updater.loss
    assert wm.task_conditioned and wm.task_embedding.num_tasks == 2
    assert wm.action_masks.tolist() == [[1.0, 1.0], [1.0, 0.0]]
    # TD-MPC2's discount rule on each task's episode length (125 and 25 agent steps)
    torch.testing.assert_close(loss.discount, torch.tensor([0.96, 0.95]))
    assert isinstance(loop.buffer.sampler, TaskBalancedSliceSampler)
    assert loop.cfg.eval_episodes == 2  # train.eval_episodes=1 of each task

    evals = tdmpc.run(cfg)
    assert set(evals[-1]["tasks"]) == set(TASKS)
    assert all(row["episodes"] == 1 for row in evals[-1]["tasks"].values())
    report = tdmpc.evaluate_run(OmegaConf.merge(cfg, {"eval_only": True}))
    assert set(report["planner"]["tasks"]) == set(TASKS) == set(report["random"]["tasks"])
    single = config(tdmpc_tiny, tmp_path, "action_repeat=8", "env=dmc/reacher-easy", "resume=true")
    with pytest.raises(CheckpointError, match="env"):
        tdmpc.run(single)


def test_told_takes_tasks_too_and_keeps_its_prioritised_replay(tdmpc_tiny, tmp_path):
    cfg = config(
        tdmpc_tiny, tmp_path, "method=tdmpc", "action_repeat=8", "model.latent_dim=16",
        "model.enc_dim=32", "model.mlp_dim=32", "batch_size=16", "steps=250",
        "train.seed_steps=150", "train.pretrain_updates=5", "train.eval_every=250",
    )  # fmt: skip
    loop = tdmpc.build(cfg)
    wm = loop.updater.loss.world_model
    assert wm.task_conditioned
    first = next(m for m in wm.encoder.module.modules() if isinstance(m, torch.nn.Linear))
    assert first.in_features == 6 + 8  # reacher's state (the widest) + the task embedding
    assert isinstance(loop.buffer.sampler, PrioritizedTrajectorySampler)  # PER over all tasks
    assert loop.updater.loss.discount == 0.99  # method=tdmpc's one discount
    latent = torch.zeros(3, 16)
    pendulum = torch.ones(3, 1, dtype=torch.long)
    assert (wm.policy_action(latent, task=pendulum)[:, 1] == 0).all()  # its unused dim
    assert set(tdmpc.run(cfg)[-1]["tasks"]) == set(TASKS)  # it trains and plans per task


@pytest.mark.parametrize(
    "extra, message",
    [
        (["obs=pixels"], "obs=state"),
        (["planner=policy"], "planner=mpc"),
        (["eval_only=true", "checkpoint={tmp}/mt30.pt"], "must be one task"),
        (["method=tdmpc", "env=[dmc/walker-walk,dmc/cartpole-swingup]"], "action_repeat per task"),
    ],
)
def test_what_a_multitask_run_cannot_take_is_named(tdmpc_tiny, tmp_path, extra, message):
    (tmp_path / "mt30.pt").touch()  # the error comes before the file is read
    extra = [e.format(tmp=tmp_path) for e in extra]
    with pytest.raises(ConfigError, match=message):
        tdmpc.train_or_evaluate(config(tdmpc_tiny, tmp_path, *extra))


@pytest.mark.parametrize("env", ["[]", "[dmc/walker-walk]", "[dmc/walker-walk,'']"])
def test_a_task_list_needs_two_named_tasks(tdmpc_tiny, tmp_path, env):
    with pytest.raises(ConfigError, match="a list of two or more env names"):
        tdmpc.run(config(tdmpc_tiny, tmp_path, f"env={env}"))


def test_the_default_run_folder_names_every_task(tdmpc_tiny):
    cfg = compose_config(tdmpc.CONFIG_DIR, overrides=[*tdmpc_tiny, ENV])
    assert cfg.output_dir == "runs/tdmpc/dmc_reacher-easy+Pendulum-v1-state-s1"
    mt10 = compose_config(tdmpc.CONFIG_DIR, overrides=["env=mw/mt10"])
    assert mt10.output_dir == "runs/tdmpc/mw_mt10-state-s1"
