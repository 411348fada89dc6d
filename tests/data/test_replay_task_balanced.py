"""The multi-task buffer's balanced sampling (``TaskBalancedSliceSampler``): the same number of
slices per task whatever each task's share of the steps, each slice inside one trajectory."""

import pytest
import torch
from tensordict import TensorDict

from tcwm_rl.data import DEFAULT_TRAJ_KEY, TaskBalancedSliceSampler, load_buffer, make_replay_buffer
from tcwm_rl.data.replay import PrioritySettings


def tasks_data(plan: list[tuple[int, int, int]]) -> TensorDict:
    """(task, trajectories, length) rows -> steps with ``task``, ``step`` and trajectory ids."""
    parts, traj = [], 0
    for task, count, length in plan:
        for _ in range(count):
            parts.append(
                TensorDict(
                    {
                        "task": torch.full((length, 1), task),
                        "step": torch.arange(length),
                        DEFAULT_TRAJ_KEY: torch.full((length,), traj),
                    },
                    [length],
                )
            )
            traj += 1
    return torch.cat(parts)


def test_each_task_gets_the_same_slices_whatever_its_share_of_the_steps():
    torch.manual_seed(0)
    buffer = make_replay_buffer(2000, slice_len=3, batch_size=31, balance_key="task")
    assert isinstance(buffer.sampler, TaskBalancedSliceSampler)
    # task 0 holds 90% of the steps; task 2's trajectories are too short for a slice
    buffer.extend(tasks_data([(0, 9, 100), (1, 1, 100), (2, 3, 2), (3, 2, 10)]))
    for _ in range(10):
        sample = buffer.sample()
        assert sample.batch_size == (31, 3)
        counts = torch.bincount(sample["task"][:, 0, 0], minlength=4).tolist()
        assert counts[2] == 0 and sorted(counts[i] for i in (0, 1, 3)) in ([10, 10, 11],)
        assert (sample["task"] == sample["task"][:, :1]).all()
        ids = sample[DEFAULT_TRAJ_KEY]
        assert (ids == ids[:, :1]).all() and (sample["step"].diff(dim=1) == 1).all()


def test_uniform_sampling_follows_the_steps_instead():
    torch.manual_seed(0)
    buffer = make_replay_buffer(2000, slice_len=3, batch_size=500)
    buffer.extend(tasks_data([(0, 9, 100), (1, 1, 100)]))
    share = (buffer.sample()["task"][:, 0, 0] == 1).float().mean().item()
    assert share < 0.2  # about 1 / 10 of the slices: the balanced sampler's 1 / 2 is its own


def test_draws_follow_the_torch_seed_and_survive_a_reload(tmp_path):
    data = tasks_data([(0, 4, 20), (1, 2, 20)])
    draws = []
    for _ in range(2):
        buffer = make_replay_buffer(500, slice_len=2, batch_size=8, balance_key="task")
        buffer.extend(data)
        torch.manual_seed(5)
        draws.append(buffer.sample()["index"])
    assert torch.equal(*draws)
    buffer.dumps(tmp_path / "saved")
    again = make_replay_buffer(500, slice_len=2, batch_size=8, balance_key="task")
    load_buffer(again, tmp_path / "saved")
    torch.manual_seed(5)
    assert torch.equal(again.sample()["index"], draws[0])


def test_no_trajectory_long_enough_and_two_samplers_are_named_errors():
    buffer = make_replay_buffer(100, slice_len=5, batch_size=4, balance_key="task")
    buffer.extend(tasks_data([(0, 2, 3)]))
    with pytest.raises(RuntimeError, match="no trajectory holds 5 steps"):
        buffer.sample()
    with pytest.raises(ValueError, match="priority and balance_key"):
        make_replay_buffer(100, 2, 4, priority=PrioritySettings(), balance_key="task")
