import pytest
import torch
from conftest import TINY, make_slice_batch

from tcwm_rl.data import make_replay_buffer
from tcwm_rl.loops import (
    CheckpointError,
    OnlineLoop,
    OnlineLoopConfig,
    TDMPCUpdater,
    load_checkpoint,
    load_optimizer_state,
    save_checkpoint,
)
from tcwm_rl.models import make_tdmpc_world_model
from tcwm_rl.objectives import TDMPCLoss

META = {"recipe": "tdmpc", "env": "dmc/cartpole-swingup", "obs": "state", "model": "tiny"}


def make_loop(tmp_path, seed: int) -> OnlineLoop:
    torch.manual_seed(seed)
    wm = make_tdmpc_world_model("observation", [5], 2, TINY)
    updater = TDMPCUpdater(TDMPCLoss(wm))
    buffer = make_replay_buffer(500, slice_len=3, batch_size=16)
    cfg = OnlineLoopConfig(
        total_env_steps=100,
        action_repeat=2,
        max_episode_steps=50,
        seed_env_steps=10,
        pretrain_updates=1,
    )
    return OnlineLoop(None, None, None, buffer, updater, None, tmp_path, cfg, META, progress=False)


def fill(buffer, seed: int = 0) -> None:
    flat = make_slice_batch(batch=40, horizon=5, seed=seed).reshape(-1)
    flat.set(("collector", "traj_ids"), torch.arange(40).repeat_interleave(5))
    buffer.extend(flat)


def params(loop: OnlineLoop) -> list[torch.Tensor]:
    return [p.detach().clone() for p in loop.updater.loss.parameters()]


def test_resume_gives_the_same_next_updates_as_an_uninterrupted_run(tmp_path):
    first = make_loop(tmp_path, seed=0)
    fill(first.buffer)
    first._update(3)
    first.state.agent_steps = 123
    first.save()
    first._update(2)  # the uninterrupted run goes on
    expected = params(first)

    resumed = make_loop(tmp_path, seed=99)  # other weights, empty buffer, other RNG
    resumed.load()
    assert resumed.state.agent_steps == 123 and len(resumed.buffer) == len(first.buffer)
    resumed._update(2)
    for a, b in zip(expected, params(resumed), strict=False):
        assert torch.equal(a, b)


def test_checkpoint_write_is_atomic(tmp_path, monkeypatch):
    path = tmp_path / "checkpoint.pt"
    save_checkpoint(path, {"value": 1}, META)

    def dies_half_way(obj, f, *args, **kwargs):
        f.write(b"half a checkpoint")
        raise KeyboardInterrupt("killed")

    monkeypatch.setattr(torch, "save", dies_half_way)
    with pytest.raises(KeyboardInterrupt):
        save_checkpoint(path, {"value": 2}, META)
    monkeypatch.undo()
    assert load_checkpoint(path, META) == {"value": 1}
    assert [p.name for p in tmp_path.iterdir()] == ["checkpoint.pt"]


def test_missing_checkpoint_is_a_clear_error(tmp_path):
    with pytest.raises(CheckpointError, match="no checkpoint at .*checkpoint.pt"):
        load_checkpoint(tmp_path / "checkpoint.pt", META)


def test_incompatible_checkpoint_names_the_field_and_overwrites_nothing(tmp_path):
    path = tmp_path / "checkpoint.pt"
    save_checkpoint(path, {"value": 1}, META)
    before = path.read_bytes()
    with pytest.raises(
        CheckpointError, match=r"env='dmc/cartpole-swingup' but this run has env='mw/reach-v3'"
    ):
        load_checkpoint(path, {**META, "env": "mw/reach-v3"})
    path.write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="cannot be read"):
        load_checkpoint(path, META)
    path.write_bytes(before)
    torch.save({"format": 99, "meta": META, "state": {}}, tmp_path / "future.pt")
    with pytest.raises(CheckpointError, match="format 99"):
        load_checkpoint(tmp_path / "future.pt", META)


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
