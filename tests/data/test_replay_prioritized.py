import pytest
import torch
from tensordict import TensorDict
from torchrl.data.replay_buffers import PrioritizedSliceSampler, SliceSampler

from tcwm_rl.data import (
    DEFAULT_TRAJ_KEY,
    PRIORITY_WEIGHT_KEY,
    PrioritySettings,
    ReplayBufferAdapter,
    load_buffer,
    make_replay_buffer,
    update_slice_priorities,
)

SETTINGS = PrioritySettings()  # TD-MPC's alpha 0.6, beta 0.4, eps 1e-6


def trajectories(lengths: list[int], first_id: int = 0) -> TensorDict:
    ids = torch.cat([torch.full((n,), first_id + i) for i, n in enumerate(lengths)])
    step = torch.cat([torch.arange(n) for n in lengths])
    return TensorDict({"step": step, DEFAULT_TRAJ_KEY: ids}, batch_size=[len(ids)])


def starts(sample: TensorDict) -> torch.Tensor:
    """The flat storage index of each slice's first step (a 1-d storage)."""
    return sample["index"][:, 0, 0]


def set_priorities(buffer, priority: dict[int, float]) -> None:
    """Give the slices starting at the keys' indices their values, as a sample of them would."""
    index = torch.tensor(list(priority)).view(-1, 1, 1).expand(-1, 2, 1)
    update_slice_priorities(
        buffer,
        TensorDict({"index": index}, [len(priority), 2]),
        torch.tensor(list(priority.values())),
    )


def reference_weights(
    held: dict[int, float], drawn: torch.Tensor, settings: PrioritySettings = SETTINGS
) -> torch.Tensor:
    """TD-MPC's weights: w = (N P(i)) ** -beta over the batch's max, P(i) = p_i^alpha / sum
    p^alpha over the slice starts the buffer holds (``held``: start -> stored priority)."""
    p = torch.tensor(list(held.values()), dtype=torch.float64) ** settings.alpha
    prob = dict(zip(held, (p / p.sum()).tolist(), strict=True))
    w = (len(held) * torch.tensor([prob[int(i)] for i in drawn], dtype=torch.float64)) ** (
        -settings.beta
    )
    return w / w.max()


def test_without_priority_the_buffer_stays_uniform():
    buffer = make_replay_buffer(100, slice_len=3, batch_size=4)
    assert type(buffer.sampler) is SliceSampler
    buffer.extend(trajectories([6, 5]))
    assert buffer.sample().get(PRIORITY_WEIGHT_KEY, None) is None
    with pytest.raises(TypeError, match=r"priority=PrioritySettings\(\)"):
        update_slice_priorities(buffer, buffer.sample(), torch.ones(4))


@pytest.mark.parametrize("num_envs", [1, 2])
def test_prioritised_slices_are_whole_slices_of_one_trajectory(num_envs):
    torch.manual_seed(0)
    buffer = make_replay_buffer(
        200, slice_len=4, batch_size=64, num_envs=num_envs, priority=SETTINGS
    )
    if num_envs == 1:
        buffer.extend(trajectories([7, 5, 30, 4, 12]))
    else:  # env 0 runs trajectories 0, 1; env 1 runs 2, 3
        data = torch.stack([trajectories([9, 11]), trajectories([4, 16], first_id=2)])
        buffer.extend(data)
    for _ in range(10):
        sample = buffer.sample()
        assert sample.batch_size == (64, 4)
        ids = sample[DEFAULT_TRAJ_KEY]
        assert torch.all(ids == ids[:, :1])
        assert torch.all(sample["step"].diff(dim=1) == 1)
        weight = sample[PRIORITY_WEIGHT_KEY]
        assert weight.shape == (64, 4) and torch.all(weight == weight[:, :1])
        assert weight.max() == 1 and weight.min() > 0
        update_slice_priorities(buffer, sample, torch.rand(64) * 10)


@pytest.mark.parametrize("num_envs", [1, 2])
def test_a_high_priority_slice_is_drawn_far_more_often(num_envs):
    torch.manual_seed(0)
    buffer = make_replay_buffer(
        40, slice_len=3, batch_size=64, num_envs=num_envs, priority=SETTINGS
    )
    if num_envs == 1:
        buffer.extend(trajectories([10, 10]))
    else:
        buffer.extend(torch.stack([trajectories([10]), trajectories([10], first_id=1)]))
    sample = buffer.sample()
    first = sample["index"][:, 0]  # [B, storage ndim]
    chosen = (first == first[0]).all(-1)
    update_slice_priorities(buffer, sample, torch.where(chosen, 100.0, 1.0))
    # 16 slice starts: 100 ** 0.6 / (100 ** 0.6 + 15) = 0.51 of the draws, uniform 1 / 16
    hits, draws, counts = 0, 0, {}
    for _ in range(50):
        drawn = buffer.sample()["index"][:, 0]
        hits += int((drawn == first[0]).all(-1).sum())
        draws += drawn.shape[0]
        for row in drawn.tolist():
            counts[tuple(row)] = counts.get(tuple(row), 0) + 1
    assert 0.44 < hits / draws < 0.58
    assert len(counts) == 16
    assert max(n for k, n in counts.items() if k != tuple(first[0].tolist())) / draws < 0.07


@pytest.mark.parametrize("settings", [SETTINGS, PrioritySettings(alpha=1.0, beta=1.0, eps=0.01)])
def test_weights_are_the_references_formula(settings):
    torch.manual_seed(0)
    buffer = make_replay_buffer(20, slice_len=2, batch_size=32, priority=settings)
    buffer.extend(trajectories([5, 4]))  # slice starts 0..3 and 5..7; 4 and 8 end trajectories
    given = {0: 0.5, 1: 2.0, 2: 0.0, 3: 7.0, 5: 1.0, 6: 3.0, 7: 0.1}
    set_priorities(buffer, given)
    held = {i: p + settings.eps for i, p in given.items()}  # the reference stores p + eps
    for _ in range(5):
        sample = buffer.sample()
        expected = reference_weights(held, starts(sample), settings)
        torch.testing.assert_close(
            sample[PRIORITY_WEIGHT_KEY][:, 0].double(), expected, atol=1e-5, rtol=0
        )
        assert sample[PRIORITY_WEIGHT_KEY].max() == 1


def test_new_steps_enter_at_the_highest_priority_held():
    torch.manual_seed(0)
    buffer = make_replay_buffer(60, slice_len=3, batch_size=256, priority=SETTINGS)
    buffer.extend(trajectories([6]))  # starts 0..3 (steps 4, 5 start no slice), all at 1.0
    assert torch.all(buffer.sample()[PRIORITY_WEIGHT_KEY] == 1)
    set_priorities(buffer, {0: 0.2, 1: 0.5, 2: 0.3, 3: 0.4})
    # the reference: the max of the slice starts (0.5 + eps), not 1.0 (the entry of the
    # ends, or TorchRL's highest priority ever)
    buffer.extend(trajectories([6], first_id=1))  # starts 6..9
    held = {0: 0.2, 1: 0.5, 2: 0.3, 3: 0.4} | dict.fromkeys(range(6, 10), 0.5)
    set_priorities(buffer, {6: 9.0})
    set_priorities(buffer, {6: 0.1})  # the highest priority now held: 0.5 again
    held[6] = 0.1
    buffer.extend(trajectories([6], first_id=2))  # starts 12..15
    held |= dict.fromkeys(range(12, 16), 0.5)
    held = {i: p + SETTINGS.eps for i, p in held.items()}
    sample = buffer.sample()
    assert set(starts(sample).tolist()) >= {1, 12, 13, 14, 15}
    torch.testing.assert_close(
        sample[PRIORITY_WEIGHT_KEY][:, 0].double(),
        reference_weights(held, starts(sample)),
        atol=1e-5,
        rtol=0,
    )


def save(buffer, path):
    ReplayBufferAdapter().save(buffer, path, args=(), kwargs={})


def load(buffer, path):
    ReplayBufferAdapter().load(
        buffer, path, map_location="cpu", tensor_load_kwargs={}, args=(), kwargs={}
    )


def draws(buffer, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    torch.manual_seed(seed)
    sample = buffer.sample()
    return sample["index"], sample[PRIORITY_WEIGHT_KEY]


@pytest.mark.parametrize("capacity", [64, 30])  # 64: saved before it filled; 30: wrapped
def test_a_saved_buffer_keeps_its_priorities_and_its_next_draws(tmp_path, capacity):
    torch.manual_seed(0)
    buffer = make_replay_buffer(capacity, slice_len=3, batch_size=16, priority=SETTINGS)
    buffer.extend(trajectories([10, 12, 9]))
    for _ in range(3):
        update_slice_priorities(buffer, buffer.sample(), torch.rand(16) * 5)
    save(buffer, tmp_path / "ckpt")
    loaded = make_replay_buffer(capacity, slice_len=3, batch_size=16, priority=SETTINGS)
    load(loaded, tmp_path / "ckpt")
    fresh = make_replay_buffer(capacity, slice_len=3, batch_size=16, priority=SETTINGS)
    fresh.extend(trajectories([10, 12, 9]))  # the same steps without their priorities
    assert not torch.equal(draws(fresh, 1)[0], draws(buffer, 1)[0])
    for seed in range(1, 4):
        (index, weight), (index_loaded, weight_loaded) = draws(buffer, seed), draws(loaded, seed)
        assert torch.equal(index, index_loaded) and torch.equal(weight, weight_loaded)
        sample = buffer.sample()
        priority = torch.rand(16)
        update_slice_priorities(buffer, sample, priority)
        update_slice_priorities(loaded, sample, priority)
    for each in (buffer, loaded):  # new steps enter at the same priority
        each.extend(trajectories([8], first_id=3))
    assert all(torch.equal(a, b) for a, b in zip(draws(buffer, 9), draws(loaded, 9), strict=True))


def test_another_capacity_takes_the_steps_and_starts_their_priorities_afresh(tmp_path):
    torch.manual_seed(0)
    buffer = make_replay_buffer(64, slice_len=3, batch_size=16, priority=SETTINGS)
    buffer.extend(trajectories([10, 12]))
    update_slice_priorities(buffer, buffer.sample(), torch.rand(16) * 5)
    save(buffer, tmp_path / "ckpt")
    for capacity in (128, 22):
        other = make_replay_buffer(capacity, slice_len=3, batch_size=16, priority=SETTINGS)
        load_buffer(other, tmp_path / "ckpt")
        assert len(other) == 22
        assert torch.all(other.sample()[PRIORITY_WEIGHT_KEY] == 1)  # every start at 1.0
    uniform = make_replay_buffer(64, slice_len=3, batch_size=16)
    uniform.extend(trajectories([10, 12]))
    save(uniform, tmp_path / "uniform")
    prioritised = make_replay_buffer(64, slice_len=3, batch_size=16, priority=SETTINGS)
    load_buffer(prioritised, tmp_path / "uniform")
    assert len(prioritised) == 22 and torch.all(prioritised.sample()[PRIORITY_WEIGHT_KEY] == 1)


def test_loading_keeps_the_buffers_own_settings(tmp_path):
    buffer = make_replay_buffer(64, slice_len=3, batch_size=16, priority=SETTINGS)
    buffer.extend(trajectories([10, 12]))
    save(buffer, tmp_path / "ckpt")
    other = PrioritySettings(alpha=0.9, beta=0.7, eps=1e-3)
    loaded = make_replay_buffer(64, slice_len=3, batch_size=16, priority=other)
    load_buffer(loaded, tmp_path / "ckpt")
    assert (loaded.sampler.alpha, loaded.sampler.beta, loaded.sampler._eps) == (0.9, 0.7, 1e-3)


@pytest.mark.parametrize(
    "field, value",
    [("alpha", -0.1), ("beta", 1.5), ("beta", -0.1), ("eps", 0.0), ("alpha", float("nan"))],
)
def test_bad_priority_settings_name_the_field(field, value):
    with pytest.raises(ValueError, match=f"PrioritySettings.{field}"):
        PrioritySettings(**{field: value})


def test_bad_priorities_are_rejected():
    buffer = make_replay_buffer(40, slice_len=3, batch_size=8, priority=SETTINGS)
    buffer.extend(trajectories([10, 10]))
    sample = buffer.sample()
    with pytest.raises(ValueError, match=r"shape \[8, 3\].*8 slices"):
        update_slice_priorities(buffer, sample, torch.ones(8, 3))
    with pytest.raises(ValueError, match="finite and >= 0"):
        update_slice_priorities(buffer, sample, torch.full((8,), -1.0))


@pytest.mark.parametrize("num_envs", [1, 2])
def test_the_steps_no_slice_starts_at_are_torchrls(num_envs):
    """The vectorised override finds the same steps as TorchRL's loop, wrapped or not."""
    buffer = make_replay_buffer(24, slice_len=4, batch_size=8, num_envs=num_envs, priority=SETTINGS)
    for first in range(0, 12, 3):  # the third batch wraps the storage
        data = trajectories([2, 5, 3], first_id=first)
        if num_envs == 2:
            data = torch.stack([data[:5], trajectories([5], first_id=first + 100)])
        buffer.extend(data)
        sampler, storage = buffer.sampler, buffer.storage
        start_idx, _, lengths = sampler._get_stop_and_length(storage)
        ours = sampler._preceding_stop_idx(storage, lengths, 4, start_idx)
        theirs = PrioritizedSliceSampler._preceding_stop_idx(
            sampler, storage, lengths, 4, start_idx
        )
        assert sorted(ours.tolist()) == sorted(theirs.tolist())
