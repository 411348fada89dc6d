"""``dataset.on_device``: the goal recipes' training rows go to a CUDA device when they take at
most 40% of its free memory, and stay in host memory otherwise (CPU, ``false``, too large)."""

import pytest
import torch
from tensordict import TensorDict

from tcwm_rl.recipes.goal import rows_on_device

CUDA = torch.device("cuda")


@pytest.fixture
def rows(monkeypatch):
    rows = TensorDict({"pixels": torch.zeros(10, 3, 4, 4, dtype=torch.uint8)}, [10])
    moved = []
    monkeypatch.setattr(TensorDict, "to", lambda self, device: moved.append(device) or "moved")
    return rows, moved


def test_rows_that_fit_go_to_the_gpu(rows):
    data, moved = rows
    assert rows_on_device(data, CUDA, "auto", free_bytes=3 * data.bytes()) == "moved"
    assert moved == [CUDA]


@pytest.mark.parametrize(
    ("device", "setting", "free"),
    [(CUDA, "auto", None), (torch.device("cpu"), "auto", 10**9), (CUDA, False, 10**9)],
)
def test_rows_stay_in_host_memory_otherwise(rows, device, setting, free):
    data, moved = rows
    free = 2 * data.bytes() if free is None else free  # more than 40% of the free memory
    assert rows_on_device(data, device, setting, free_bytes=free) is data and not moved


def test_data_fits_on_a_cuda_device_within_40_percent_of_its_free_memory():
    from tcwm_rl.utils.memory import fits_on_device

    assert fits_on_device(40, CUDA, free_bytes=100) and not fits_on_device(41, CUDA, 100)
    assert not fits_on_device(1, torch.device("cpu"), free_bytes=100)


def test_a_replay_buffer_in_host_memory_moves_its_samples_to_the_sample_device():
    from torchrl.envs.transforms import DeviceCastTransform

    from tcwm_rl.data import make_replay_buffer

    steps = TensorDict(
        {"observation": torch.randn(20, 2), ("collector", "traj_ids"): torch.zeros(20).long()},
        [20],
    )
    buffer = make_replay_buffer(64, 3, 4, storage_device="cpu", sample_device="meta")
    cast = buffer._transform[0]
    assert isinstance(cast, DeviceCastTransform) and cast.device == torch.device("meta")
    cast._sync_device = lambda: None  # what it waits on for a CUDA target (none for "meta")
    buffer.extend(steps)
    assert buffer.sample()["observation"].device == torch.device("meta")
    same = make_replay_buffer(64, 3, 4, storage_device="cpu", sample_device="cpu")
    same.extend(steps)
    assert len(same._transform) == 0 and same.sample()["observation"].device.type == "cpu"
