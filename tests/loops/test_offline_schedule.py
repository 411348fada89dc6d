"""The offline loop's training schedule: LeWM's lr schedule step by step (against the formula of
stable-pretraining's ``LinearWarmupCosineAnnealingLR``), epochs counted in windows, bf16
autocast, and resume in the middle of the warm-up."""

import math

import pytest
import torch
from tensordict import TensorDict
from torch import nn
from torchrl.objectives import LossModule

from tcwm_rl.data import make_window_buffer
from tcwm_rl.loops import OfflineLoop, OfflineLoopConfig
from tcwm_rl.loops.lr_schedule import make_lr_scheduler, warmup_length
from tcwm_rl.loops.offline import epoch_steps

BASE_LR = 5e-5


def reference_lr(base: float, last_epoch: int, warmup_steps: int, max_steps: int) -> float:
    """stable_pretraining/optim/lr_scheduler.py: ``LinearWarmupCosineAnnealingLR.get_lr`` with
    its defaults ``warmup_start_lr=0``, ``eta_min=0``, written out from its code."""
    warmup_start_lr, eta_min = 0.0, 0.0
    if last_epoch < warmup_steps:
        return warmup_start_lr + (base - warmup_start_lr) * last_epoch / warmup_steps
    progress = (last_epoch - warmup_steps) / (max_steps - warmup_steps)
    return eta_min + (base - eta_min) * (1 + math.cos(math.pi * progress)) / 2


class ToyLoss(LossModule):
    """MSE of a Linear on windows of ``x`` [B, W, 3]; records whether autocast was on."""

    def __init__(self) -> None:
        super().__init__()
        self.net = nn.Linear(3, 1)
        self.seen: list[tuple[bool, torch.dtype]] = []

    def forward(self, td):
        out = self.net(td["x"])
        self.seen.append((torch.is_autocast_enabled("cpu"), out.dtype))
        return TensorDict({"loss_mse": (out.float() - 1).square().mean()}, batch_size=[])


def rows(lengths: list[int]) -> TensorDict:
    """Rows of consecutive episodes of the given lengths (``episode`` ids 0, 1, ...)."""
    episode = torch.cat([torch.full((n,), i) for i, n in enumerate(lengths)])
    return TensorDict({"x": torch.randn(len(episode), 3), "episode": episode}, [len(episode)])


def make_loop(tmp_path, name: str, lengths=(12, 9, 7), batch=4, **config) -> OfflineLoop:
    torch.manual_seed(0)
    loss = ToyLoss()
    buffer = make_window_buffer(rows(list(lengths)), window=4, batch_size=batch)
    optimizer = torch.optim.AdamW(loss.parameters(), lr=BASE_LR, weight_decay=1e-3)
    settings = {"log_every": 1, "checkpoint_every": 1000, "progress": False, **config}
    return OfflineLoop(loss, buffer, optimizer, OfflineLoopConfig(**settings), tmp_path / name)


@pytest.mark.parametrize("fraction,total", [(0.01, 250), (0.1, 250), (0.01, 1)])
def test_warmup_cosine_is_the_references_schedule_at_every_update(fraction, total):
    # stable-pretraining steps LeWM's scheduler after every optimiser step (Module.training_step,
    # manual optimisation: Lightning never steps it), so update k runs at get_lr(last_epoch=k)
    warmup = warmup_length(total, 0, fraction)
    assert warmup == max(1, int(fraction * total))  # lewm.py: max(1, int(0.01 * total_steps))
    param = nn.Parameter(torch.zeros(1))
    optimizer = torch.optim.SGD([param], lr=BASE_LR)
    scheduler = make_lr_scheduler(optimizer, "warmup_cosine", total, warmup)
    for k in range(total):
        expected = reference_lr(BASE_LR, k, warmup, total)
        assert optimizer.param_groups[0]["lr"] == pytest.approx(expected, rel=1e-12, abs=1e-20)
        optimizer.step()
        scheduler.step()
    assert optimizer.param_groups[0]["lr"] == 0.0  # the position after the last update


def test_loop_trains_at_the_reference_lr_per_update_or_per_epoch(tmp_path):
    # windows of 4 steps: 9 + 6 + 4 = 19; batch 4 -> 4 updates per epoch; 5 epochs -> 20 updates
    common = {"epochs": 5, "steps": None, "lr_schedule": "warmup_cosine", "warmup_fraction": 0.2}
    step = make_loop(tmp_path, "step", **common)
    step.run()
    assert step.config.steps_per_epoch == 4 and step.num_updates == 20 and step.config.warmup == 4
    lrs = [h["lr"] for h in step.history]
    assert lrs == pytest.approx([reference_lr(BASE_LR, k, 4, 20) for k in range(20)], rel=1e-12)
    assert lrs[0] == 0.0  # LeWM's first update runs at lr 0
    # epoch: the scheduler steps once per epoch, still sized in updates (as LeWM's config reads)
    epoch = make_loop(tmp_path, "epoch", schedule_interval="epoch", **common)
    epoch.run()
    expected = [reference_lr(BASE_LR, k // 4, 4, 20) for k in range(20)]
    assert [h["lr"] for h in epoch.history] == pytest.approx(expected, rel=1e-12)
    assert max(h["lr"] for h in epoch.history) == pytest.approx(BASE_LR)  # epoch 4 of 4 warm-up


def test_an_epoch_counts_whole_batches_of_training_windows(tmp_path):
    # windows of 4 within each episode: 7 + 4 + 0 + 1 = 12 (one of 3 steps has none)
    buffer = make_window_buffer(rows([10, 7, 3, 4]), window=4, batch_size=5)
    assert epoch_steps(buffer) == 2  # floor(12 / 5): drop_last, as LeWM's DataLoader
    # LeWM's clips start at every env step: an episode of n model steps of frame skip 5 is
    # 5n env steps and holds 5n - 5 * 4 + 1 clips: 31 + 16 + 1 (+ 0) = 48, floor(48 / 5) = 9
    assert epoch_steps(buffer, window_offsets=5) == 9
    loop = make_loop(tmp_path, "run", lengths=(10, 7, 3, 4), batch=5, steps=None, epochs=3)
    assert loop.config.total_steps == 6
    loop.run()
    assert loop.num_updates == 6
    with pytest.raises(
        ValueError, match=r"(?s)12 windows of 4 steps for a batch of 13.*train\.steps"
    ):
        make_loop(tmp_path, "small", lengths=(10, 7, 3, 4), batch=13, steps=None, epochs=1)
    steps = make_loop(tmp_path, "steps", steps=7)  # train.steps needs no epoch size
    assert steps.config.total_steps == 7 and steps.config.steps_per_epoch is None


def test_steps_and_epochs_are_one_or_the_other():
    with pytest.raises(ValueError, match=r"exactly one of train\.steps.*steps=10, epochs=2"):
        OfflineLoopConfig(steps=10, epochs=2)
    with pytest.raises(ValueError, match=r"exactly one of train\.steps"):
        OfflineLoopConfig(steps=None)
    with pytest.raises(ValueError, match="train.epochs must be an integer >= 1"):
        OfflineLoopConfig(steps=None, epochs=0)
    with pytest.raises(ValueError, match="train.warmup_steps .*train.warmup_fraction"):
        OfflineLoopConfig(warmup_steps=10, warmup_fraction=0.01)
    with pytest.raises(ValueError, match=r"train\.schedule_interval.*'step', 'epoch'"):
        OfflineLoopConfig(schedule_interval="batch")
    with pytest.raises(ValueError, match=r"train\.precision.*'fp32', 'bf16'"):
        OfflineLoopConfig(precision="fp16")
    with pytest.raises(ValueError, match=r"train\.lr_schedule.*warmup_cosine"):
        OfflineLoopConfig(lr_schedule="linear")


@pytest.mark.parametrize(
    "precision,enabled,dtype", [("bf16", True, torch.bfloat16), ("fp32", False, torch.float32)]
)
def test_bf16_autocasts_the_update_and_keeps_fp32_weights(tmp_path, precision, enabled, dtype):
    loop = make_loop(tmp_path, precision, steps=2, precision=precision)
    loop.run()
    assert loop.loss.seen == [(enabled, dtype)] * 2
    assert all(p.dtype == torch.float32 for p in loop.loss.parameters())
    state = loop.optimizer.state[loop.loss.net.weight]
    assert state["exp_avg"].dtype == torch.float32


@pytest.mark.parametrize("interval", ["step", "epoch"])
def test_resume_mid_warmup_continues_the_same_lr_sequence(tmp_path, interval):
    # 5 epochs of 4 updates, a warm-up of 10 positions: stopped after update 5 (inside the
    # second epoch and the warm-up), resumed, it makes the updates of an uninterrupted run
    config = {
        "steps": None,
        "epochs": 5,
        "lr_schedule": "warmup_cosine",
        "warmup_steps": 10,
        "schedule_interval": interval,
    }
    whole = make_loop(tmp_path, "whole", **config)
    whole.run()
    part = make_loop(tmp_path, "part", **config)
    for _ in range(5):
        part.update()
    part.save()
    resumed = make_loop(tmp_path, "part", **config)
    resumed.run(resume=True)
    assert [h["lr"] for h in resumed.history] == [h["lr"] for h in whole.history[5:]]
    assert resumed.scheduler.state_dict() == whole.scheduler.state_dict()
    for a, b in zip(resumed.loss.parameters(), whole.loss.parameters(), strict=True):
        torch.testing.assert_close(a, b)


def test_a_checkpoint_without_scheduler_state_resumes_at_its_update_count(tmp_path, monkeypatch):
    # checkpoints written before the loop saved its scheduler: the lr was a function of the count
    config = {"steps": 8, "lr_schedule": "cosine", "warmup_steps": 3}
    whole = make_loop(tmp_path, "whole", **config)
    whole.run()
    part = make_loop(tmp_path, "part", **config)
    for _ in range(4):
        part.update()
    monkeypatch.setattr(part, "state_dict", lambda: {"history": part.history})
    part.save()
    resumed = make_loop(tmp_path, "part", **config)
    resumed.run(resume=True)
    assert [h["lr"] for h in resumed.history] == [h["lr"] for h in whole.history[4:]]
