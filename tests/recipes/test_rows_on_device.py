"""``dataset.on_device``: the goal recipes' training rows go to a CUDA device when they take at
most half its free memory, and stay in host memory otherwise (CPU, ``false``, too large)."""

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
    assert rows_on_device(data, CUDA, "auto", free_bytes=2 * data.bytes()) == "moved"
    assert moved == [CUDA]


@pytest.mark.parametrize(
    ("device", "setting", "free"),
    [(CUDA, "auto", None), (torch.device("cpu"), "auto", 10**9), (CUDA, False, 10**9)],
)
def test_rows_stay_in_host_memory_otherwise(rows, device, setting, free):
    data, moved = rows
    free = data.bytes() if free is None else free  # more than half of the free memory
    assert rows_on_device(data, device, setting, free_bytes=free) is data and not moved
