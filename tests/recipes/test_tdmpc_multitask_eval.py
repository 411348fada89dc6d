"""``eval_only=true checkpoint=<multi-task TD-MPC2 .pt>``: one task of a multi-task checkpoint
evaluated with our planner (tiny state dicts of the official multi-task layout, built key by key
in tests/test_convert_tdmpc2_multitask.py; no download)."""

import json

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModuleBase

from tcwm_rl.convert import CheckpointMismatchError
from tcwm_rl.convert.tdmpc2_tasks import (
    TASK_SETS,
    TaskAdapter,
    UnknownTaskError,
    multitask_checkpoint,
    reference_task_name,
)
from tcwm_rl.modules.task import TaskEmbedding
from tcwm_rl.recipes import tdmpc
from tcwm_rl.recipes.config import compose_config
from tcwm_rl.recipes.validation import ConfigError
from tests.test_convert_tdmpc2_multitask import ENC, reference_state_dict

TASKS = ["walker-walk", "Pendulum-v1", "cheetah-run"]  # Pendulum-v1: obs 3, action 1


def config(tmp_path, tdmpc_tiny, *extra):
    overrides = [
        *tdmpc_tiny,
        f"model.enc_dim={ENC}",  # the state dicts' widths
        "train.eval_episodes=1",
        f"output_dir={tmp_path / 'eval'}",
        "eval_only=true",
        *extra,
    ]
    return compose_config(tdmpc.CONFIG_DIR, overrides=overrides)


def save(tmp_path, sd, name="mt.pt"):
    torch.save({"model": sd}, tmp_path / name)
    return tmp_path / name


def test_eval_only_evaluates_one_task_with_its_embedding_row(tmp_path, tdmpc_tiny, monkeypatch):
    sd = reference_state_dict(3, 4, obs_dim=5, action_dims=[2, 1, 2])  # obs padded 3 -> 5
    path = save(tmp_path, sd)
    cfg = config(tmp_path, tdmpc_tiny, f"checkpoint={path}", f"task_set=[{','.join(TASKS)}]")
    seen = set()
    forward = TaskEmbedding.forward

    def spy(self, task):
        seen.update(task.flatten().tolist())
        return forward(self, task)

    monkeypatch.setattr(TaskEmbedding, "forward", spy)
    report = tdmpc.train_or_evaluate(cfg)
    assert seen == {1}  # Pendulum-v1's row, in every encoding, rollout and policy call
    assert (report["task"], report["task_index"], report["episodes"]) == ("Pendulum-v1", 1, 1)
    written = json.loads((tmp_path / "eval" / "eval_checkpoint.json").read_text())
    assert written["planner"]["returns"] == report["planner"]["returns"]


def test_the_loaded_model_is_the_checkpoint_at_its_padded_widths(tmp_path, tdmpc_tiny):
    sd = reference_state_dict(3, 4, obs_dim=5, action_dims=[2, 1, 2])
    cfg = config(tmp_path, tdmpc_tiny, f"checkpoint={save(tmp_path, sd)}")
    tasks = multitask_checkpoint(sd, cfg.env, TASKS)
    assert (tasks.index, tasks.num_tasks, tasks.task_dim, tasks.obs_dim, tasks.action_dim) == (
        1,
        3,
        4,
        5,
        2,
    )
    loop = tdmpc.build(cfg, tasks=tasks)
    tdmpc.load_reference_state(loop.updater.loss, sd)
    wm = loop.updater.loss.world_model
    torch.testing.assert_close(wm.task_embedding.embedding.weight, sd["_task_emb.weight"])
    torch.testing.assert_close(wm.action_masks, sd["_action_masks"])
    td = loop.eval_env.reset()
    action = loop.policy(td)["action"]
    assert action.shape == loop.eval_env.action_spec.shape  # cut to the env's 1 dim
    assert td["observation"].shape[-1] == 3  # the env's own observation is left as it was


def test_an_env_missing_from_the_task_list_is_named_with_the_tasks(tmp_path, tdmpc_tiny):
    sd = reference_state_dict(30, 4, obs_dim=5, action_dims=[1] * 30)
    cfg = config(tmp_path, tdmpc_tiny, f"checkpoint={save(tmp_path, sd)}")
    with pytest.raises(
        UnknownTaskError,
        match=r"env=Pendulum-v1 .* not a task of the multi-task checkpoint \(30 tasks\); its "
        r"tasks: walker-stand, walker-walk, .*, pendulum-spin\.",
    ):
        tdmpc.train_or_evaluate(cfg)


def test_a_task_list_that_does_not_fit_the_checkpoint_is_named(tmp_path, tdmpc_tiny):
    sd = reference_state_dict(3, 4, obs_dim=5, action_dims=[2, 1, 2])
    with pytest.raises(UnknownTaskError, match="task_set has 30 tasks, the checkpoint's .* 3 rows"):
        multitask_checkpoint(sd, "dmc/walker-walk", "mt30")
    with pytest.raises(UnknownTaskError, match="of 3 tasks is neither mt30 nor mt80"):
        multitask_checkpoint(sd, "dmc/walker-walk")
    # the task order swapped: Pendulum-v1 at row 0, whose mask keeps 2 action dims
    swapped = ["Pendulum-v1", "walker-walk", "cheetah-run"]
    path = save(tmp_path, sd)
    cfg = config(tmp_path, tdmpc_tiny, f"checkpoint={path}", f"task_set=[{','.join(swapped)}]")
    with pytest.raises(
        CheckpointMismatchError, match=r"_action_masks row 0 .* keeps 2 action dims"
    ):
        tdmpc.train_or_evaluate(cfg)


def test_reference_task_names_and_their_index_in_mt30_and_mt80():
    assert reference_task_name("dmc/walker-walk") == "walker-walk"
    assert reference_task_name("dmc/cartpole-swingup_sparse") == "cartpole-swingup-sparse"
    assert reference_task_name("mw/assembly-v3") == "mw-assembly"
    assert reference_task_name("Pendulum-v1") == "Pendulum-v1"
    assert (len(TASK_SETS["mt30"]), len(TASK_SETS["mt80"])) == (30, 80)
    assert TASK_SETS["mt80"][:30] == TASK_SETS["mt30"]
    sd = reference_state_dict(80, 4, obs_dim=5, action_dims=[1] * 80)
    assert multitask_checkpoint(sd, "dmc/walker-walk").index == 1
    assert multitask_checkpoint(sd, "mw/assembly-v3").index == 30
    assert multitask_checkpoint(sd, "mw/hand-insert-v3", "mt80").index == 79


class Echo(TensorDictModuleBase):
    """Writes as action the task index then the padded observation's width, as floats."""

    in_keys, out_keys = ["observation", "task"], ["action"]

    def forward(self, td):
        obs = td["observation"]
        width = torch.full_like(td["task"], obs.shape[-1]).float()
        return td.set("action", torch.cat([td["task"].float(), width, obs], -1))


def test_task_adapter_pads_adds_the_task_and_cuts_the_action():
    adapter = TaskAdapter(Echo(), task=7, obs_dim=5, action_dim=3)
    assert adapter.in_keys == ["observation"]
    td = TensorDict({"observation": torch.ones(2, 3)}, batch_size=[2])
    action = adapter(td)["action"]
    torch.testing.assert_close(action, torch.tensor([[7.0, 5.0, 1.0]] * 2))
    assert "task" not in td and td["observation"].shape == (2, 3)


def test_task_set_needs_a_checkpoint(tmp_path, tdmpc_tiny):
    cfg = compose_config(
        tdmpc.CONFIG_DIR, overrides=[*tdmpc_tiny, f"output_dir={tmp_path}", "task_set=mt80"]
    )
    with pytest.raises(ConfigError, match="task_set names the task list of a multi-task"):
        tdmpc.train_or_evaluate(cfg)
    bad = compose_config(tdmpc.CONFIG_DIR, overrides=[*tdmpc_tiny, "task_set=mt10"])
    with pytest.raises(ConfigError, match="task_set must be null or one of 'mt30', 'mt80'"):
        tdmpc.train_or_evaluate(bad)
