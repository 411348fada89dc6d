import pytest
import torch
from tensordict import TensorDict

from tcwm_rl.data import DEFAULT_TRAJ_KEY, buffer_snapshot, make_replay_buffer, restore_buffer


def trajectories(lengths: list[int]) -> TensorDict:
    ids = torch.cat([torch.full((n,), i) for i, n in enumerate(lengths)])
    step = torch.cat([torch.arange(n) for n in lengths])
    return TensorDict({"step": step, DEFAULT_TRAJ_KEY: ids}, batch_size=[len(ids)])


def test_slices_are_consecutive_and_never_cross_trajectories():
    torch.manual_seed(0)
    buffer = make_replay_buffer(1000, slice_len=4, batch_size=64)
    buffer.extend(trajectories([7, 5, 30, 4, 12]))
    for _ in range(20):
        sample = buffer.sample()
        assert sample.batch_size == (64, 4)
        ids = sample[DEFAULT_TRAJ_KEY]
        assert torch.all(ids == ids[:, :1])
        assert torch.all(sample["step"].diff(dim=1) == 1)


def test_snapshot_round_trip_keeps_order_across_a_wrap_and_a_new_capacity():
    buffer = make_replay_buffer(10, slice_len=2, batch_size=2)
    buffer.extend(trajectories([13]))  # wraps: items 3..12 remain
    snapshot = buffer_snapshot(buffer)
    assert snapshot["step"].tolist() == list(range(3, 13))
    bigger = make_replay_buffer(50, slice_len=2, batch_size=2)
    restore_buffer(bigger, snapshot)
    assert len(bigger) == 10 and buffer_snapshot(bigger)["step"].tolist() == list(range(3, 13))
    restore_buffer(bigger, None)
    assert len(bigger) == 0 and buffer_snapshot(bigger) is None


def test_bad_sizes_are_rejected():
    with pytest.raises(ValueError, match="capacity"):
        make_replay_buffer(2, slice_len=4, batch_size=8)
    with pytest.raises(ValueError, match="batch_size"):
        make_replay_buffer(100, slice_len=4, batch_size=0)
