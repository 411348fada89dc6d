import json
import os
import shutil
from pathlib import Path

import pytest
import torch
from torchrl.checkpoint import CheckpointRotation

from tcwm_rl.data import make_replay_buffer, read_buffer
from tcwm_rl.loops import (
    CheckpointError,
    OnlineLoop,
    OnlineLoopConfig,
    TDMPCUpdater,
    find_checkpoint,
    load_checkpoint,
    load_optimizer_state,
)
from tcwm_rl.models import make_tdmpc_world_model
from tcwm_rl.objectives import TDMPCLoss
from tcwm_rl.utils.checkpoint import write_digests

META = {"recipe": "tdmpc", "env": "dmc/cartpole-swingup", "obs": "state", "model": "tiny"}


@pytest.fixture
def loop_of(tmp_path, tiny_size):
    """``loop_of(seed, capacity=500)``: an online loop of a tiny model checkpointing to
    ``tmp_path`` (no envs: the tests fill its buffer and update it directly)."""

    def make(seed: int, capacity: int = 500) -> OnlineLoop:
        torch.manual_seed(seed)
        wm = make_tdmpc_world_model("observation", [5], 2, tiny_size)
        updater = TDMPCUpdater(TDMPCLoss(wm))
        buffer = make_replay_buffer(capacity, slice_len=3, batch_size=16)
        cfg = OnlineLoopConfig(
            total_steps=100,
            action_repeat=2,
            max_episode_steps=50,
            seed_steps=10,
            pretrain_updates=1,
        )
        return OnlineLoop(
            None, None, None, buffer, updater, None, tmp_path, cfg, META, progress=False
        )

    return make


@pytest.fixture
def fill(slice_batch_of):
    """``fill(buffer, seed=0)``: 40 trajectories of 5 steps into ``buffer``."""

    def extend(buffer, seed: int = 0) -> None:
        flat = slice_batch_of(batch=40, horizon=5, seed=seed).reshape(-1)
        flat.set(("collector", "traj_ids"), torch.arange(40).repeat_interleave(5))
        buffer.extend(flat)

    return extend


def params(loop: OnlineLoop) -> list[torch.Tensor]:
    return [p.detach().clone() for p in loop.updater.loss.parameters()]


def train(loop: OnlineLoop, updates: int) -> None:
    """``updates`` updates on samples of the loop's buffer, as the loop makes them."""
    for _ in range(updates):
        loop.updater.step(loop.buffer.sample())


def disk_bytes(folder) -> int:
    """The bytes of the files under ``folder`` (their sizes, sparse or not)."""
    return sum(f.stat().st_size for f in folder.rglob("*") if f.is_file())


# 500: room for the 200 steps; 100_000: a buffer allocated for a long run, 0.2% filled
@pytest.mark.parametrize("capacity", [500, 100_000])
def test_resume_gives_the_same_next_updates_as_an_uninterrupted_run(
    tmp_path, loop_of, fill, capacity
):
    first = loop_of(seed=0, capacity=capacity)
    fill(first.buffer)
    train(first, 3)
    first.state.agent_steps = 123
    first.save()
    train(first, 2)  # the uninterrupted run goes on
    expected = params(first)

    resumed = loop_of(seed=99, capacity=capacity)  # other weights, empty buffer, other RNG
    resumed.load()
    assert resumed.state.agent_steps == 123 and len(resumed.buffer) == len(first.buffer)
    train(resumed, 2)
    for a, b in zip(expected, params(resumed), strict=False):
        assert torch.equal(a, b)


def test_the_checkpoint_holds_the_buffers_filled_rows_not_its_capacity(tmp_path, loop_of, fill):
    loop = loop_of(seed=0, capacity=100_000)
    fill(loop.buffer)  # 200 of 100k rows
    path = loop.save()
    manifest = json.loads((path / "manifest.json").read_text())
    buffer_dir = path / manifest["components"]["replay_buffer"]["path"]
    row_bytes = sum(v.element_size() * v[0].numel() for v in loop.buffer[:1].values(True, True))
    assert disk_bytes(buffer_dir) < 250 * row_bytes + 20_000  # 200 rows and metadata
    assert read_buffer(buffer_dir).shape == (200,)


def test_checkpoint_folder_holds_the_buffer_as_memmap_files(tmp_path, loop_of, fill):
    loop = loop_of(seed=0)
    fill(loop.buffer)
    loop.state.agent_steps = 100
    path = loop.save()
    assert path == find_checkpoint(tmp_path) and path.name.startswith("checkpoint-")
    manifest = json.loads((path / "manifest.json").read_text())
    assert set(manifest["components"]) == {"updater", "loop", "replay_buffer", "rng"}
    metadata = {"format": 3, "step": 100, "meta": META, "digests": "sha256"}  # agent steps
    assert manifest["metadata"] == metadata
    buffer_dir = path / manifest["components"]["replay_buffer"]["path"]
    assert list((buffer_dir / "storage").rglob("*.memmap"))  # TorchRL's dumps, not a pickle
    saved = load_checkpoint(tmp_path, META)
    assert saved["loop"]["agent_steps"] == 100 and saved["updater"]["num_updates"] == 0
    stored = read_buffer(saved["replay_buffer"])
    assert torch.equal(stored["observation"], loop.buffer.storage[:200]["observation"])


def test_a_resume_may_change_the_buffer_capacity(tmp_path, loop_of, fill, slice_batch_of):
    first = loop_of(seed=0, capacity=150)
    fill(first.buffer)  # 200 steps into 150: the oldest 50 are gone
    first.save()
    bigger = loop_of(seed=1, capacity=1000)
    bigger.load()
    newest = slice_batch_of(batch=40, horizon=5, seed=0).reshape(-1)[50:]
    assert len(bigger.buffer) == 150
    assert torch.equal(bigger.buffer.storage[:150]["observation"], newest["observation"])
    smaller = loop_of(seed=1, capacity=100)
    smaller.load()
    assert torch.equal(smaller.buffer.storage[:100]["observation"], newest["observation"][50:])


def test_a_save_killed_half_way_leaves_the_previous_checkpoint(
    tmp_path, monkeypatch, loop_of, fill
):
    loop = loop_of(seed=0)
    fill(loop.buffer)
    loop.state.agent_steps = 10
    first = loop.save()
    loop.state.agent_steps = 20

    def dies_half_way():  # the components before it are written by then
        raise KeyboardInterrupt("killed")

    monkeypatch.setattr(loop.updater, "state_dict", dies_half_way)
    with pytest.raises(KeyboardInterrupt):
        loop.save()
    monkeypatch.undo()
    assert find_checkpoint(tmp_path) == first
    assert load_checkpoint(tmp_path, META)["loop"]["agent_steps"] == 10
    assert sorted(p.name for p in tmp_path.iterdir()) == [first.name]
    # a SIGKILL leaves TorchRL's hidden stage folder: never read, removed by the next save
    (tmp_path / f".{first.name}.stage-0123").mkdir()
    assert find_checkpoint(tmp_path) == first
    second = loop.save()
    assert sorted(p.name for p in tmp_path.iterdir()) == [first.name, second.name]


def test_a_checkpoint_is_on_disk_before_its_name_is_published(tmp_path, loop_of, fill, disk_events):
    """Every file and folder of the checkpoint fsynced before the rename that publishes it,
    the run folder after: a power cut cannot leave checkpoint-<n>/ over empty files."""
    loop = loop_of(seed=0)
    fill(loop.buffer)
    path = loop.save()
    [(_, staged, _)] = [e for e in disk_events if e[0] == "rename" and e[2] == str(path)]
    renamed = disk_events.index(("rename", staged, str(path)))
    synced = {Path(e[1]) for e in disk_events[:renamed] if e[0] == "fsync"}
    tree = [path, *path.rglob("*")]
    assert any(p.suffix == ".memmap" for p in tree)  # the buffer's rows among them
    assert {Path(os.path.realpath(staged)) / p.relative_to(path) for p in tree} <= synced
    assert ("fsync", os.path.realpath(tmp_path)) in disk_events[renamed + 1 :]


def test_saves_never_replace_a_folder_and_a_kill_before_pruning_keeps_the_new_one(
    tmp_path, monkeypatch, loop_of, fill
):
    """TorchRL's publish moves an existing folder aside before renaming the new one in (no
    checkpoint between the two renames); a new name at every save means it never does."""
    loop = loop_of(seed=0)
    fill(loop.buffer)
    renames = []
    real_replace = os.replace

    def replace(src, dst):
        renames.append((os.fspath(dst), os.path.exists(dst)))
        real_replace(src, dst)

    monkeypatch.setattr(os, "replace", replace)
    for _ in range(3):  # the same step three times, as LeWM's save after recalibrating
        loop.save()
    published = [exists for dst, exists in renames if "/checkpoint-" in dst]
    assert len(published) == 3 and not any(published)

    def killed(self):
        raise KeyboardInterrupt("killed")

    monkeypatch.setattr(CheckpointRotation, "prune", killed)
    loop.state.agent_steps = 7
    with pytest.raises(KeyboardInterrupt):
        loop.save()
    assert load_checkpoint(tmp_path, META)["loop"]["agent_steps"] == 7


def test_missing_checkpoint_is_a_clear_error(tmp_path):
    with pytest.raises(CheckpointError, match="no checkpoint at .*checkpoint-<n>"):
        load_checkpoint(tmp_path, META)
    (tmp_path / "checkpoint.pt").write_bytes(b"an old run's file")
    with pytest.raises(
        CheckpointError, match="checkpoint.pt is an earlier version.s single-file checkpoint"
    ):
        load_checkpoint(tmp_path, META)


def test_incompatible_checkpoint_names_the_field_and_overwrites_nothing(tmp_path, loop_of, fill):
    loop = loop_of(seed=0)
    fill(loop.buffer)
    path = loop.save()
    manifest, digests = path / "manifest.json", path / "digests.json"
    before, before_digests = manifest.read_bytes(), digests.read_bytes()
    with pytest.raises(
        CheckpointError, match=r"env='dmc/cartpole-swingup' but this run has env='mw/reach-v3'"
    ):
        load_checkpoint(tmp_path, {**META, "env": "mw/reach-v3"})
    manifest.write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="manifest.json cannot be read"):
        load_checkpoint(path, META)
    future = json.loads(before)
    future["metadata"]["format"] = 99
    manifest.write_text(json.dumps(future))
    write_digests(path)  # a later version's checkpoint, whole
    with pytest.raises(CheckpointError, match="format 99"):
        load_checkpoint(tmp_path, META)
    manifest.write_bytes(before)
    digests.write_bytes(before_digests)
    assert load_checkpoint(tmp_path, META)["loop"]["agent_steps"] == 0
    shutil.rmtree(path)
    with pytest.raises(CheckpointError, match="no checkpoint"):
        loop_of(seed=0).load()


def test_loaded_optimizer_state_takes_its_parameters_layout():
    """A fused-Adam state saved in NCHW layout (before the convs went channels_last) must not
    scramble the updates of channels_last parameters."""
    torch.manual_seed(0)
    weight, grad = torch.randn(8, 9, 7, 7), torch.randn(8, 9, 7, 7)

    def two_steps(channels_last: bool, loader) -> torch.Tensor:
        fmt = torch.channels_last if channels_last else torch.contiguous_format
        param = torch.nn.Parameter(weight.clone().to(memory_format=fmt))
        optim = torch.optim.Adam([param], lr=0.1, fused=True)
        param.grad = grad.clone().to(memory_format=fmt)
        optim.step()
        saved = optim.state_dict()  # as an older, NCHW checkpoint holds it
        for key in ("exp_avg", "exp_avg_sq"):
            saved["state"][0][key] = saved["state"][0][key].contiguous()
        loader(optim, saved)
        param.grad = grad.clone().to(memory_format=fmt)
        optim.step()
        return param.detach().contiguous()

    reference = two_steps(False, torch.optim.Optimizer.load_state_dict)
    assert torch.allclose(two_steps(True, load_optimizer_state), reference, atol=1e-6)
    plain = two_steps(True, torch.optim.Optimizer.load_state_dict)
    assert not torch.allclose(plain, reference, atol=1e-3)  # the bug this guards against


def test_a_checkpoint_from_before_the_method_group_reads_as_tdmpc2(tmp_path, loop_of, fill):
    loop = loop_of(seed=0)  # META has no "method": a checkpoint written before method= existed
    fill(loop.buffer)
    loop.save()
    assert load_checkpoint(tmp_path, {**META, "method": "tdmpc2"})["loop"]["agent_steps"] == 0
    with pytest.raises(CheckpointError, match="method='tdmpc2' but this run has method='tdmpc'"):
        load_checkpoint(tmp_path, {**META, "method": "tdmpc"})
