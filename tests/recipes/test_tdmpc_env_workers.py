"""Online TD-MPC with several env worker processes (``env_workers``): the batch of envs in
one planner call, each env's trajectories a column of the buffer with ids of its own, slices
that never cross them, and a resume that continues them."""

import pytest
import torch

from tcwm_rl.data import DEFAULT_TRAJ_KEY, read_buffer
from tcwm_rl.envs import make_batched_env
from tcwm_rl.loops import CheckpointError, load_checkpoint
from tcwm_rl.recipes import tdmpc
from tcwm_rl.recipes.config import compose_config
from tcwm_rl.recipes.validation import ConfigError

META = {"recipe": "tdmpc", "env": "Pendulum-v1"}


def _config(tdmpc_tiny, *overrides: str):
    return compose_config(tdmpc.CONFIG_DIR, overrides=[*tdmpc_tiny, *overrides])


def test_two_env_workers_train_and_resume_with_their_own_trajectories(tmp_path, tdmpc_tiny):
    run = [f"output_dir={tmp_path}", "env_workers=2"]
    tdmpc.run(_config(tdmpc_tiny, *run, "steps=200"))
    assert torch.get_num_threads() == 1  # the closed ParallelEnv left num_threads as set
    before = load_checkpoint(tmp_path, META)
    assert before["loop"]["agent_steps"] == 200
    steps = read_buffer(before["replay_buffer"])
    assert steps.shape == (2, 100)  # each env's 100 agent steps, its own column
    ids = steps[DEFAULT_TRAJ_KEY]
    assert not set(ids[0].tolist()) & set(ids[1].tolist())
    # worker i is seeded seed + i: the two envs start from different states
    assert not torch.equal(steps["observation"][0, 0], steps["observation"][1, 0])

    loop = tdmpc.build(_config(tdmpc_tiny, *run, "steps=400", "resume=true"))
    loop.load()
    sample = loop.buffer.sample()
    traj = sample[DEFAULT_TRAJ_KEY]
    assert torch.all(traj == traj[:, :1])  # no slice crosses a trajectory
    evals = loop.run(resume=True)
    after = load_checkpoint(tmp_path, META)
    assert after["loop"]["agent_steps"] == 400 and evals[-1]["agent_steps"] == 400
    resumed = read_buffer(after["replay_buffer"])[DEFAULT_TRAJ_KEY]
    assert resumed.shape == (2, 200) and torch.equal(resumed[:, :100], ids)
    assert resumed[:, 100:].min() > ids.max()  # the resumed collector's ids follow the buffer's

    with pytest.raises(CheckpointError, match="env_workers=2 but this run has env_workers=1"):
        tdmpc.run(_config(tdmpc_tiny, f"output_dir={tmp_path}", "steps=600", "resume=true"))


def test_a_batched_env_steps_its_workers_as_one_batch():
    env = make_batched_env("Pendulum-v1", 2, seed=3, num_threads=1)
    try:
        assert env.batch_size == torch.Size([2])
        rollout = env.rollout(3)
        assert rollout.shape == (2, 3)
        assert not torch.equal(rollout["observation"][0], rollout["observation"][1])
    finally:
        env.close()
    with pytest.raises(ValueError, match="names several tasks"):
        make_batched_env("mw/mt10", 2, seed=0, num_threads=1)


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        (["env_workers=2", "env=mw/mt10"], "env_workers=2 batches copies of one task"),
        (["env_workers=2", "steps=201"], "steps must be a multiple of env_workers"),
        (["env_workers=0"], "env_workers must be"),
    ],
)
def test_bad_env_workers_name_the_setting(tmp_path, tdmpc_tiny, overrides, message):
    with pytest.raises(ConfigError, match=message):
        tdmpc.run(_config(tdmpc_tiny, f"output_dir={tmp_path}", *overrides))
    assert not any(tmp_path.iterdir())  # nothing written
