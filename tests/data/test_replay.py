import pytest
import torch
from tensordict import TensorDict
from torchrl.collectors import Collector
from torchrl.envs import GymEnv, SerialEnv
from torchrl.envs.utils import RandomPolicy

from tcwm_rl.data import DEFAULT_TRAJ_KEY, load_buffer, make_replay_buffer, read_buffer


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


def test_saved_buffer_reloads_in_order_across_a_wrap_and_a_new_capacity(tmp_path):
    buffer = make_replay_buffer(10, slice_len=2, batch_size=2)
    buffer.extend(trajectories([13]))  # wraps: items 3..12 remain
    buffer.dumps(tmp_path / "saved")
    assert read_buffer(tmp_path / "saved")["step"].tolist() == list(range(3, 13))
    same = make_replay_buffer(10, slice_len=2, batch_size=2)
    load_buffer(same, tmp_path / "saved")  # TorchRL's loads: the storage as it was
    assert torch.equal(same.storage[:10]["step"], buffer.storage[:10]["step"])
    bigger = make_replay_buffer(50, slice_len=2, batch_size=2)
    load_buffer(bigger, tmp_path / "saved")
    assert len(bigger) == 10 and bigger.storage[:10]["step"].tolist() == list(range(3, 13))
    smaller = make_replay_buffer(4, slice_len=2, batch_size=2)
    load_buffer(smaller, tmp_path / "saved")  # the newest steps win
    assert smaller.storage[:4]["step"].tolist() == list(range(9, 13))


def test_buffer_takes_a_collectors_env_by_time_batches_as_they_come(tmp_path):
    """[E, T] batches of a TorchRL collector over E envs: slices follow one env's trajectory
    across batch boundaries (T here is shorter than a slice)."""
    torch.manual_seed(0)
    env = SerialEnv(2, lambda: GymEnv("Pendulum-v1"))
    env.set_seed(0)
    collector = Collector(env, RandomPolicy(env.action_spec), frames_per_batch=8, total_frames=80)
    buffer = make_replay_buffer(80, slice_len=6, batch_size=16, num_envs=2)
    for batch in collector:
        assert batch.shape == (2, 4)
        buffer.extend(batch)
    collector.shutdown()
    assert len(buffer) == 80
    sample = buffer.sample()
    assert sample.batch_size == (16, 6)
    ids = sample[DEFAULT_TRAJ_KEY]
    assert torch.all(ids == ids[:, :1])
    # consecutive steps of one trajectory: each step starts where the previous one ended
    assert torch.equal(sample["next", "observation"][:, :-1], sample["observation"][:, 1:])
    buffer.dumps(tmp_path / "saved")
    assert read_buffer(tmp_path / "saved").batch_size == (2, 40)
    with pytest.raises(ValueError, match=r"shape \[4\].*\[2, T\].*num_envs=1"):
        buffer.extend(batch[0])
    with pytest.raises(ValueError, match=r"\[T\] batches.*num_envs=2"):
        make_replay_buffer(80, slice_len=6, batch_size=16).extend(batch)
    shared = batch.clone()
    shared[DEFAULT_TRAJ_KEY] = torch.zeros(2, 4, dtype=torch.long)
    with pytest.raises(ValueError, match="appears in several envs"):
        buffer.extend(shared)


def test_bad_sizes_are_rejected():
    with pytest.raises(ValueError, match="capacity"):
        make_replay_buffer(2, slice_len=4, batch_size=8)
    with pytest.raises(ValueError, match="batch_size"):
        make_replay_buffer(100, slice_len=4, batch_size=0)
