"""Resume never trains past the end and takes the config's optimiser settings; the NaN guard
keeps the last checkpoint finite; diagnostics inside a loss return NaN instead of raising;
a training run killed with SIGKILL at random points and resumed ends as an uninterrupted one
(issue 24, cases 3-6)."""

import hashlib
import math
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from torch import nn

from tcwm_rl.loops import (
    OfflineLoop,
    OfflineLoopConfig,
    RunStopped,
    find_checkpoint,
    load_checkpoint,
)
from tcwm_rl.loops.logging import make_logger
from tcwm_rl.loops.updater import NonFiniteLossError, NonFiniteStateError
from tcwm_rl.objectives.statistics import effective_rank
from tcwm_rl.recipes import lewm, tdmpc
from tcwm_rl.recipes.config import compose_config

# 40 random agent steps, 4 pretraining updates, then one update per step; evaluations and
# checkpoints every 48 agent steps (batches of 4)
ONLINE = [
    "train.seed_steps=40",
    "train.pretrain_updates=4",
    "train.eval_every=48",
    "train.checkpoint_every=48",
    "train.log_every=1",
]
META = {"recipe": "tdmpc", "env": "Pendulum-v1"}


@pytest.fixture
def online(tdmpc_tiny):
    """``online(out, *overrides)``: the tiny TD-MPC2 config of ``ONLINE`` writing to ``out``."""

    def make(out, *extra: str):
        overrides = [*tdmpc_tiny, *ONLINE, *extra, f"output_dir={out}"]
        return compose_config(tdmpc.CONFIG_DIR, overrides=overrides)

    return make


def tree_bytes(folder) -> dict[str, str]:
    """Every file under ``folder`` by relative path: its sha256."""
    return {
        str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(folder.rglob("*"))
        if p.is_file()
    }


def all_finite(state) -> bool:
    """Whether every floating tensor of a nested checkpoint component is finite."""
    if torch.is_tensor(state):
        return not state.is_floating_point() or bool(torch.isfinite(state).all())
    if isinstance(state, dict):
        return all(all_finite(v) for v in state.values())
    if isinstance(state, list | tuple):
        return all(all_finite(v) for v in state)
    return True


# --- case 3: a finished run resumed; steps= raised -------------------------------------------
def test_a_finished_online_run_resumed_changes_no_byte_and_says_so(tmp_path, online, capsys):
    tdmpc.run(online(tmp_path, "steps=48"))
    before = tree_bytes(tmp_path)
    capsys.readouterr()
    for steps in (48, 20):  # the same length, and a shorter one
        evals = tdmpc.run(online(tmp_path, f"steps={steps}", "resume=true"))
        assert evals[-1]["agent_steps"] == 48
        err = capsys.readouterr().err
        assert f"already at 48 agent steps of {steps} (steps)" in err
        assert "raise steps= to continue" in err
        assert tree_bytes(tmp_path) == before  # checkpoint, logs, curve, config: all as they were


def test_online_resume_with_twice_the_steps_continues_as_an_uninterrupted_run(
    tmp_path, online, loop_counters
):
    whole = tdmpc.build(online(tmp_path / "whole", "steps=96"))
    whole.run()
    tdmpc.run(online(tmp_path / "half", "steps=48"))
    resumed = tdmpc.build(online(tmp_path / "half", "steps=96", "resume=true"))
    resumed.run(resume=True)
    assert loop_counters(resumed) == loop_counters(whole)

    def saved_steps(out):  # the loop's step of every checkpoint written, in order
        rows = (out / "logs" / "scalars" / "eval" / "env_steps.csv").read_text().split()
        return [int(r.split(",")[0]) for r in rows]

    assert saved_steps(tmp_path / "half") == saved_steps(tmp_path / "whole") == [48, 96]


class ToyLoss(nn.Module):
    """MSE of a Linear on windows of ``x`` (a LossModule's contract: ``loss_*`` terms)."""

    def __init__(self) -> None:
        super().__init__()
        self.net = nn.Linear(3, 1)

    def forward(self, td):
        from tensordict import TensorDict

        return TensorDict({"loss_mse": (self.net(td["x"]) - 1).square().mean()}, batch_size=[])


def toy_loop(out, lr: float = 1e-2, weight_decay: float = 1e-3, logger=None, **config):
    """An offline loop over 3 episodes of random rows (windows of 4, batch 4)."""
    from tensordict import TensorDict

    from tcwm_rl.data import make_window_buffer

    torch.manual_seed(0)
    episode = torch.cat([torch.full((n,), i) for i, n in enumerate((12, 9, 7))])
    rows = TensorDict({"x": torch.randn(len(episode), 3), "episode": episode}, [len(episode)])
    loss = ToyLoss()
    buffer = make_window_buffer(rows, window=4, batch_size=4)
    optimizer = torch.optim.AdamW(loss.parameters(), lr=lr, weight_decay=weight_decay)
    settings = {"log_every": 1, "checkpoint_every": 5, "progress": False, **config}
    return OfflineLoop(loss, buffer, optimizer, OfflineLoopConfig(**settings), out, logger)


def test_a_finished_offline_run_resumed_trains_logs_and_saves_nothing(tmp_path, capsys):
    def loop(steps):
        return toy_loop(tmp_path, logger=make_logger("csv", tmp_path, "logs"), steps=steps)

    loop(10).run()
    before = tree_bytes(tmp_path)
    for steps in (10, 6):
        resumed = loop(steps)
        assert resumed.run(resume=True) == {} and resumed.num_updates == 10
        err = capsys.readouterr().err
        assert f"already at 10 updates of {steps} (train.steps)" in err
        assert "raise train.steps= to continue" in err
        assert tree_bytes(tmp_path) == before


def test_a_signal_stops_an_offline_run_after_an_update_and_resume_ends_as_uninterrupted(
    tmp_path,
):
    whole = toy_loop(tmp_path / "whole", steps=12)
    whole.run()
    loop = toy_loop(tmp_path / "cut", steps=12)
    update, handler = loop.update, signal.getsignal(signal.SIGTERM)

    def update_then_signal():
        metrics = update()
        if loop.num_updates == 7:  # between the periodic saves at 5 and 10
            os.kill(os.getpid(), signal.SIGTERM)
        return metrics

    loop.update = update_then_signal
    with pytest.raises(RunStopped) as stop:
        loop.run()
    assert stop.value.code == 143 and stop.value.done == 7 and "updates" in str(stop.value)
    assert signal.getsignal(signal.SIGTERM) is handler  # the run's handler is undone
    assert stop.value.checkpoint == find_checkpoint(tmp_path / "cut")
    assert load_checkpoint(tmp_path / "cut", loop.meta)["updater"]["num_updates"] == 7
    resumed = toy_loop(tmp_path / "cut", steps=12)
    resumed.run(resume=True)
    for a, b in zip(resumed.loss.parameters(), whole.loss.parameters(), strict=True):
        assert torch.equal(a, b)
    assert untimed(resumed.history) == untimed(whole.history)


def test_offline_resume_with_twice_the_steps_equals_an_uninterrupted_run(tmp_path):
    whole = toy_loop(tmp_path / "whole", steps=20)
    whole.run()
    toy_loop(tmp_path / "half", steps=10).run()
    resumed = toy_loop(tmp_path / "half", steps=20)
    resumed.run(resume=True)
    assert resumed.num_updates == 20
    for a, b in zip(resumed.loss.parameters(), whole.loss.parameters(), strict=True):
        assert torch.equal(a, b)
    assert untimed(resumed.history) == untimed(whole.history)


# --- case 4: a finite loss whose step blows the weights up -----------------------------------
def test_online_weights_blown_up_by_a_finite_loss_stop_before_the_save(tmp_path, online):
    loop = tdmpc.build(online(tmp_path, "steps=144"))
    step, policy = loop.updater.step, loop.updater.optimizers["policy"]

    def blow_up(batch):  # the last update before the save at 96 agent steps: lr 1e39
        if loop.updater.num_updates == 4 + 56 - 1:  # pretraining, then one per step from 44
            for group in policy.param_groups:
                group["lr"] = 1e39  # the policy's step is its update's last: a finite loss
        return step(batch)

    loop.updater.step = blow_up
    with pytest.raises(NonFiniteStateError, match=r"optimiser 'policy'|'world_model\.policy"):
        loop.run()
    kept = load_checkpoint(tmp_path, META)
    assert kept["loop"]["agent_steps"] == 48  # the earlier checkpoint, not one at 96
    assert all_finite(kept["updater"])
    resumed = tdmpc.build(online(tmp_path, "steps=144", "resume=true"))
    resumed.run(resume=True)
    assert resumed.state.agent_steps == 144 and all_finite(resumed.updater.state_dict())


def test_offline_weights_blown_up_by_a_finite_loss_keep_the_last_good_checkpoint(tmp_path):
    loop = toy_loop(tmp_path, steps=10, grad_clip=0.0)
    step = loop.updater.step

    def blow_up(batch):  # the update before the save at 10: an infinite lr, a finite loss
        if loop.num_updates == 9:
            loop.optimizer.param_groups[0]["lr"] = math.inf
        return step(batch)

    loop.updater.step = blow_up
    with pytest.raises(NonFiniteStateError, match=r"'net\.(weight|bias)'.*after 10 updates"):
        loop.run()
    assert load_checkpoint(tmp_path, {})["updater"]["num_updates"] == 5
    assert all_finite(load_checkpoint(tmp_path, {})["updater"])
    resumed = toy_loop(tmp_path, steps=10, grad_clip=0.0)
    resumed.run(resume=True)
    assert resumed.num_updates == 10
    assert all(torch.isfinite(p).all() for p in resumed.loss.parameters())


def test_lewm_diverging_on_resume_keeps_its_finite_checkpoint_and_resumes_at_a_lower_lr(lewm_cfg):
    common = ("train.grad_clip=0", "eval.episodes=2")
    lewm.run(lewm_cfg(*common, "train.steps=10"))
    # resumed at lr 1e3 (the config's lr wins), it diverges before its save at 20
    diverging = lewm_cfg(*common, "train.steps=20", "optim.lr=1e3", "resume=true")
    with pytest.raises(NonFiniteLossError, match=r"became nan|NaN/inf"):
        lewm.run(diverging)
    kept = load_checkpoint(diverging.output_dir, {"recipe": "lewm"})
    assert kept["updater"]["num_updates"] == 10 and all_finite(kept["updater"])
    # the message's advice works on resume
    report = lewm.run(lewm_cfg(*common, "train.steps=20", "optim.lr=1e-3", "resume=true"))
    assert report["train_updates"] == 20


# --- case 5: optimiser settings of the config win on resume ----------------------------------
def test_online_resume_takes_the_configs_lr_and_says_so(tmp_path, online, capsys):
    tdmpc.run(online(tmp_path, "steps=48"))
    capsys.readouterr()
    same = tdmpc.build(online(tmp_path, "steps=96", "resume=true"))
    same.load()
    assert capsys.readouterr().err == ""  # no override: the checkpoint's values stand
    lrs = {n: [g["lr"] for g in o.param_groups] for n, o in same.updater.optimizers.items()}
    assert lrs == {"model": [pytest.approx(9e-5), 3e-4], "policy": [3e-4]}

    changed = tdmpc.build(online(tmp_path, "steps=96", "resume=true", "optim.lr=1e-3"))
    changed.run(resume=True)
    err = capsys.readouterr().err
    assert (
        "optimiser 'policy' group 0: lr=0.001 from the config replaces the checkpoint's 0.0003"
        in err
    )
    assert "optimiser 'model' group 1: lr=0.001" in err
    lrs = {n: [g["lr"] for g in o.param_groups] for n, o in changed.updater.optimizers.items()}
    assert lrs == {"model": [pytest.approx(3e-4), 1e-3], "policy": [1e-3]}
    assert changed.state.agent_steps == 96  # and the optimiser's moments were kept
    saved = load_checkpoint(tmp_path, META)["updater"]["optimizers"]["policy"]
    assert saved["param_groups"][0]["lr"] == 1e-3


def test_offline_resume_takes_the_configs_lr_and_weight_decay_and_the_schedule_follows(
    tmp_path, capsys
):
    schedule = {"lr_schedule": "warmup_cosine", "warmup_steps": 4, "checkpoint_every": 10}
    toy_loop(tmp_path, steps=10, **schedule).run()
    capsys.readouterr()
    same = toy_loop(tmp_path, steps=10, **schedule)
    same.load()
    assert capsys.readouterr().err == ""
    assert same.optimizer.param_groups[0]["lr"] == 0.0  # the checkpoint's: its schedule's end
    # resumed with steps raised, another lr and another weight decay
    resumed = toy_loop(tmp_path, lr=2e-2, weight_decay=0.1, steps=20, **schedule)
    resumed.load()
    err = capsys.readouterr().err
    assert "group 0: lr=0.02 from the config replaces the checkpoint's 0.01" in err
    assert "group 0: weight_decay=0.1 from the config replaces the checkpoint's 0.001" in err
    group = resumed.optimizer.param_groups[0]
    assert resumed.scheduler.base_lrs == [2e-2] and group["weight_decay"] == 0.1
    factor = resumed.config.lr_factor(resumed.scheduler.last_epoch)
    assert 0 < factor < 1 and group["lr"] == pytest.approx(2e-2 * factor, rel=1e-12)
    resumed.run()
    assert resumed.num_updates == 20
    assert resumed.optimizer.param_groups[0]["lr"] == 0.0  # the schedule's end, at any base


# --- case 6: a diagnostic never raises on non-finite values ---------------------------------
def test_effective_rank_of_non_finite_embeddings_is_nan():
    x = torch.randn(8, 4)
    assert 1 <= float(effective_rank(x)) <= 4
    for bad in (math.nan, math.inf):
        x[0, 0] = bad
        assert math.isnan(float(effective_rank(x)))


def test_lewm_with_a_diverging_lr_stops_with_the_named_nan_error(lewm_cfg):
    cfg = lewm_cfg("optim.lr=1e6", "train.grad_clip=0", "train.steps=20")
    with pytest.raises(NonFiniteLossError, match="loss_pred became nan at update 1"):
        lewm.run(cfg)
    assert not list(Path(cfg.output_dir).glob("checkpoint-*"))


# --- kill -9 at random points ----------------------------------------------------------------
@pytest.mark.slow  # each Python process imports for 10-20 s here
def test_a_run_killed_at_random_points_and_resumed_ends_as_an_uninterrupted_run(
    tmp_path, tdmpc_tiny, loop_counters
):
    run = [*tdmpc_tiny, "steps=300", "train.checkpoint_every=40", "train.eval_every=100"]
    whole = tdmpc.build(
        compose_config(tdmpc.CONFIG_DIR, overrides=[*run, f"output_dir={tmp_path / 'whole'}"])
    )
    whole.run()

    out, rng, saved_at, killed = tmp_path / "killed", random.Random(24), 0, 0
    for kill in range(3):
        resume = f"resume={'true' if kill else 'false'}"
        command = [sys.executable, "-m", "tcwm_rl.recipes.tdmpc", *run, f"output_dir={out}"]
        log = (tmp_path / f"stderr-{kill}.txt").open("w")
        process = subprocess.Popen([*command, resume], stderr=log, stdout=subprocess.DEVNULL)
        start = find_checkpoint(out) if kill else None
        deadline = time.monotonic() + 300
        # a save of this process, then a random moment: mid-batch, -update, -evaluation or -save
        while process.poll() is None and (list(out.glob("checkpoint-*")) or [None])[-1] == start:
            assert time.monotonic() < deadline, (tmp_path / f"stderr-{kill}.txt").read_text()
            time.sleep(0.02)
        time.sleep(rng.uniform(0.0, 1.5))
        if process.poll() is not None:  # finished before the kill
            break
        process.send_signal(signal.SIGKILL)
        process.wait(timeout=60)
        killed += 1
        steps = load_checkpoint(out, META)["loop"]["agent_steps"]  # it loads
        assert saved_at <= steps < 300  # a kill loses at most the work since the last save
        saved_at = steps

    assert killed >= 2
    resumed = tdmpc.build(
        compose_config(tdmpc.CONFIG_DIR, overrides=[*run, f"output_dir={out}", "resume=true"])
    )
    resumed.run(resume=True)
    assert loop_counters(resumed) == loop_counters(whole)
    assert load_checkpoint(out, META)["loop"]["agent_steps"] == 300
    logged = (out / "logs" / "scalars" / "eval" / "env_steps.csv").read_text().split()
    assert [int(row.split(",")[0]) for row in logged] == [100, 200, 300]  # each once


def untimed(history: list[dict]) -> list[dict]:
    """A loop's logged history without its wall times (``update_s``), which no resume repeats."""
    assert all(h["update_s"] > 0 for h in history)
    return [{k: v for k, v in h.items() if k != "update_s"} for h in history]
