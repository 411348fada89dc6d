"""Several tasks as one env (``envs/multitask.py``): tasks in turn, the state padded, the task
written, each task's own action dims passed on; named errors for tasks that cannot share."""

import pytest
import torch
from torchrl.envs.utils import check_env_specs

from tcwm_rl.envs import make_env
from tcwm_rl.envs.multitask import (
    MW_MT10,
    MultiTaskEnv,
    MultiTaskError,
    env_tasks,
    is_multitask,
)

pytest.importorskip("dm_control")
TASKS = ["dmc/cartpole-swingup", "dmc/reacher-easy"]  # state 5 and 6, actions 1 and 2


@pytest.fixture
def multi():
    return make_env(TASKS, seed=3)


def test_names_and_task_sets():
    assert env_tasks("mw/mt10") == list(MW_MT10) and len(MW_MT10) == 10
    assert env_tasks(TASKS) == TASKS and env_tasks("dmc/walker-walk") == ["dmc/walker-walk"]
    assert is_multitask("mw/mt10") and is_multitask(TASKS)
    assert not is_multitask("mw/reach-v3")
    import metaworld

    assert [f"mw/{name}" for name in metaworld.MT10(seed=0).train_classes] == list(MW_MT10)


def test_specs_pad_the_state_and_take_the_widest_action(multi):
    check_env_specs(multi)
    assert multi.observation_spec["observation"].shape == (6,)
    assert multi.action_spec.shape == (2,)
    assert multi.task_names == tuple(TASKS) and multi.action_dims == (1, 2)
    assert multi.episode_lengths == (500, 500) and multi.max_episode_steps == 500


def test_tasks_take_turns_and_each_sees_its_own_env(multi):
    singles = [make_env(name, seed=3 + i) for i, name in enumerate(TASKS)]
    for episode in range(4):
        task = episode % 2
        first = multi.reset()
        assert first["task"].tolist() == [task]
        single = singles[task].reset()
        width = single["observation"].shape[-1]
        torch.testing.assert_close(first["observation"][:width], single["observation"])
        assert (first["observation"][width:] == 0).all()
        # the widest action; its dims past the task's must not reach the task's env
        action = torch.tensor([0.3, -0.7])
        out = multi.step(first.set("action", action))["next"]
        ref = singles[task].step(single.set("action", action[: multi.action_dims[task]]))["next"]
        torch.testing.assert_close(out["observation"][:width], ref["observation"])
        torch.testing.assert_close(out["reward"], ref["reward"])
        assert out["task"].tolist() == [task]


def test_a_rollout_keeps_one_task_per_episode(multi):
    rollout = multi.rollout(30, auto_reset=True)
    assert (rollout["task"] == 0).all() and (rollout[("next", "task")] == 0).all()
    assert (multi.rollout(3)["task"] == 1).all()


def test_tasks_with_other_observations_are_a_named_error():
    state = make_env("dmc/cartpole-swingup")
    pixels = make_env("dmc/reacher-easy", obs_type="pixels", image_size=32)
    with pytest.raises(MultiTaskError, match="observations differ in kind"):
        MultiTaskEnv([state, pixels], ["dmc/cartpole-swingup", "dmc/reacher-easy"])
    repeat4 = make_env("dmc/reacher-easy", action_repeat=4)
    with pytest.raises(MultiTaskError, match="action repeats differ"):
        MultiTaskEnv([state, repeat4], ["dmc/cartpole-swingup", "dmc/reacher-easy"])
    small = make_env("dmc/reacher-easy", obs_type="pixels", image_size=16)
    with pytest.raises(MultiTaskError, match="'pixels' observations differ"):
        MultiTaskEnv([pixels, small], ["a", "b"])


@pytest.mark.parametrize(
    "env, message",
    [
        (["dmc/cartpole-swingup"], "two or more tasks"),
        (["dmc/cartpole-swingup", "dmc/cartpole-swingup"], "named twice"),
        (["mw/mt10", "dmc/cartpole-swingup"], "task sets"),
    ],
)
def test_bad_task_lists_are_named(env, message):
    with pytest.raises(MultiTaskError, match=message):
        make_env(env)


def test_metaworld_tasks_keep_success_and_its_final_step_rule():
    pytest.importorskip("metaworld")
    multi = make_env(["mw/reach-v3", "mw/push-v3"], seed=1)
    assert "success" in multi.observation_spec
    assert multi.episode_success == "final"
    mixed = make_env(["mw/reach-v3", "dmc/cartpole-swingup"], action_repeat=2)
    assert "success" not in mixed.observation_spec  # only some tasks report it
    assert mixed.observation_spec["observation"].shape == (39,)
