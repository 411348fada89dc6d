"""The online loop (tcwm_rl.loops.online) on a tiny TD-MPC2 run: exact step counts in agent
steps, the evaluation rows in both units, the training returns behind the learning curve,
progress bars, a finished run resumed, a run stopped by a signal and resumed, and a
checkpoint that counted env steps refused."""

import os
import re
import signal

import numpy as np
import pytest
import torch

from tcwm_rl.envs import make_env
from tcwm_rl.loops import (
    CheckpointError,
    RunStopped,
    evaluate,
    find_checkpoint,
    load_checkpoint,
    plot_learning_curve,
)
from tcwm_rl.loops import online as online_module
from tcwm_rl.recipes import tdmpc
from tcwm_rl.recipes.config import compose_config

# 101 agent steps at action_repeat 2 (202 physics steps; one Pendulum episode is 100 agent
# steps), the first 100 random
RUN = [
    "steps=101",
    "train.seed_steps=100",
    "train.eval_every=auto",
    "train.eval_episodes=2",
    "train.checkpoint_every=50",
]


@pytest.fixture(scope="module")
def tiny_loop(tdmpc_tiny):
    """``tiny_loop(out, *overrides)``: the online loop of a tiny TD-MPC2 run writing to ``out``."""

    def build(out, *extra: str) -> online_module.OnlineLoop:
        overrides = [*tdmpc_tiny, *RUN, *extra, f"output_dir={out}"]
        return tdmpc.build(compose_config(tdmpc.CONFIG_DIR, overrides=overrides))

    return build


@pytest.fixture(scope="module")
def finished(tmp_path_factory, tiny_loop):
    out = tmp_path_factory.mktemp("run")
    loop = tiny_loop(out)
    return out, loop, loop.run()


def test_steps_n_collects_exactly_n_agent_steps_and_n_times_action_repeat_physics(finished):
    out, loop, evals = finished
    assert loop.cfg.eval_every == 25  # auto: min(5000, steps // 4)
    assert loop.state.agent_steps == 101 and len(loop.buffer) == 101
    assert evals[-1]["agent_steps"] == 101 and evals[-1]["env_steps"] == 202
    assert loop.env_steps == 202
    saved = load_checkpoint(out, loop.meta)
    assert saved["loop"]["agent_steps"] == 101


def test_step_counts_are_agent_steps_with_tdmpc2s_auto_rules(tmp_path, tdmpc_tiny):
    autos = ["train.seed_steps=auto", "train.pretrain_updates=auto", "train.eval_every=auto"]
    cfg = compose_config(
        tdmpc.CONFIG_DIR, overrides=[*tdmpc_tiny, *autos, "steps=30000", f"output_dir={tmp_path}"]
    )
    loop = tdmpc.build(cfg)
    # Pendulum: episodes of 100 agent steps, so seed steps max(1000, 5 x 100)
    assert (loop.cfg.total_steps, loop.cfg.action_repeat) == (30000, 2)
    assert (loop.cfg.seed_steps, loop.cfg.pretrain_updates) == (1000, 1000)
    assert loop.cfg.eval_every == 5000  # min(5000, steps // 4)
    assert loop.buffer.storage.max_size == 30001  # one per agent step
    defaults = compose_config(tdmpc.CONFIG_DIR).train
    assert (defaults.checkpoint_every, defaults.log_every) == (5000, 500)


def test_evaluation_rows_carry_both_units_the_std_and_every_episodes_return(finished):
    out, _, evals = finished
    assert [e["agent_steps"] for e in evals] == [28, 56, 84, 101]
    assert [e["env_steps"] for e in evals] == [56, 112, 168, 202]
    for row in evals:
        assert len(row["returns"]) == 2
        assert row["return"] == pytest.approx(sum(row["returns"]) / 2)
        assert row["return_std"] == pytest.approx(np.std(row["returns"]))
    scalars = out / "logs" / "scalars" / "eval"

    def logged(name: str) -> list[tuple[int, float]]:  # (logger step, value)
        lines = (scalars / f"{name}.csv").read_text().split()
        return [(int(step), float(value)) for step, value in (x.split(",") for x in lines)]

    assert logged("env_steps") == [(28, 56), (56, 112), (84, 168), (101, 202)]
    assert [step for step, _ in logged("return_std")] == [28, 56, 84, 101]  # agent steps
    assert not (scalars / "returns.csv").exists()  # scalars only


def test_training_returns_are_kept_in_agent_steps_for_the_learning_curve(finished):
    out, loop, _ = finished
    ((steps, value),) = loop.state.train_returns  # the one episode that ended, at 100
    assert steps == 100 and value < 0
    assert (out / "learning_curve.png").is_file()
    assert load_checkpoint(out, loop.meta)["loop"]["train_returns"] == [(100, value)]


def test_a_finished_run_resumed_collects_nothing_and_writes_no_checkpoint(
    finished, monkeypatch, tiny_loop
):
    out, first, evals = finished
    checkpoint = find_checkpoint(out)
    stamp = (checkpoint / "manifest.json").stat().st_mtime_ns

    def no_collector(*args, **kwargs):
        raise AssertionError("a finished run built a collector")

    monkeypatch.setattr(online_module, "Collector", no_collector)
    resumed = tiny_loop(out, "resume=true")
    assert resumed.run(resume=True) == evals
    assert (
        resumed.state.agent_steps == 101
        and resumed.state.train_returns == first.state.train_returns
    )
    assert find_checkpoint(out) == checkpoint
    assert (checkpoint / "manifest.json").stat().st_mtime_ns == stamp


def test_progress_bars_show_rates_on_stderr_and_none_without_progress(tmp_path, capsys, tiny_loop):
    # seed 100 agent steps, then 40 pretraining updates; one evaluation at the end
    short = ["steps=104", "train.eval_every=100000", "train.eval_episodes=1"]
    tiny_loop(tmp_path / "bars", "progress=true", "train.pretrain_updates=40", *short).run()
    err = capsys.readouterr().err
    assert re.search(r"pretraining.*\d+(\.\d+)?(update/s|s/update)", err), err[-2000:]
    assert re.search(r"eval \(1 ep\).*\d+(\.\d+)?(step/s|s/step)", err)
    assert "random (1 ep)" in err and "agent steps (x2 = physics steps)" in err
    tiny_loop(tmp_path / "quiet", "progress=false", *short).run()
    assert capsys.readouterr().err == ""


def test_evaluations_under_their_bars_act_as_plain_evaluate(tmp_path, tiny_loop):
    """The planner's and the random policy's episodes of ``evaluate_models``, each under a
    bar that ticks per step, are ``evaluate``'s (the random ones the env's own draws)."""
    loop = tiny_loop(tmp_path)
    loop.eval_env = make_env("Pendulum-v1", seed=3)
    torch.manual_seed(0)
    report = loop.evaluate_models(2, {})
    env = make_env("Pendulum-v1", seed=3)
    torch.manual_seed(0)
    assert report["planner"]["returns"] == evaluate(env, loop.policy, 2, 100).returns
    assert report["random"]["returns"] == evaluate(env, None, 2, 100).returns


# A run of seconds for the stop tests: 100 random steps, 8 pretraining updates, 12 planned
# steps; checkpoints at 52 and 104 agent steps, evaluations at 104 and the end, train
# metrics logged at every batch.
STOP_RUN = [
    "steps=112",
    "train.pretrain_updates=8",
    "train.eval_every=104",
    "train.eval_episodes=1",
    "train.checkpoint_every=52",
    "train.log_every=1",
]


def interrupt_at(loop, method: str, when) -> None:
    """SIGTERM this process from inside ``loop``'s ``method`` (``"updater.step"``,
    ``"buffer.extend"``) once ``when(loop)`` holds, as a scheduler would."""
    owner_name, name = method.split(".")
    owner = getattr(loop, owner_name)
    real = getattr(owner, name)

    def call(*args, **kwargs):
        out = real(*args, **kwargs)
        if when(loop):
            os.kill(os.getpid(), signal.SIGTERM)
        return out

    setattr(owner, name, call)


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory, tiny_loop):
    out = tmp_path_factory.mktemp("whole")
    loop = tiny_loop(out, *STOP_RUN)
    loop.run()
    return out, loop


def train_rows_at(out, step: int) -> dict[str, list[str]]:
    """The train scalars logged at ``step``, by name: their ``step,value`` rows."""
    folder = out / "logs" / "scalars" / "train"
    rows = {p.stem: p.read_text().split() for p in folder.glob("*.csv")}
    return {name: [r for r in lines if r.startswith(f"{step},")] for name, lines in rows.items()}


@pytest.mark.parametrize(
    "method, when, stopped_at",
    [  # after the 3rd pretraining update (a new save); after the batch that reaches 104 agent
        # steps (its evaluation and checkpoint done: no second save)
        ("updater.step", lambda loop: loop.updater.num_updates == 3, 100),
        ("buffer.extend", lambda loop: len(loop.buffer) == 104, 104),
    ],
    ids=["mid-pretraining", "between-batches"],
)
def test_a_signal_stops_at_a_safe_point_and_resume_ends_as_an_uninterrupted_run(
    tmp_path, tiny_loop, uninterrupted, method, when, stopped_at, loop_counters
):
    whole_out, whole = uninterrupted
    loop = tiny_loop(tmp_path, *STOP_RUN)
    interrupt_at(loop, method, when)
    handler = signal.getsignal(signal.SIGTERM)
    with pytest.raises(RunStopped) as stop:
        loop.run()
    assert stop.value.code == 128 + signal.SIGTERM == 143
    assert "SIGTERM" in str(stop.value) and "resume=true" in str(stop.value)
    assert signal.getsignal(signal.SIGTERM) is handler  # the run's handler is undone
    saved = load_checkpoint(tmp_path, loop.meta)
    # the second save: after the one at 52, the stop's (at 104 the periodic one, not again)
    assert stop.value.checkpoint == find_checkpoint(tmp_path)
    assert stop.value.checkpoint.name == "checkpoint-000000000001"
    assert saved["loop"]["agent_steps"] == stopped_at
    if method == "updater.step":  # the burst stops after its 3rd update, its rest waits
        assert (saved["loop"]["pretrain_done"], saved["loop"]["pretrained"]) == (3, False)
        assert saved["updater"]["num_updates"] == 3
    resumed = tiny_loop(tmp_path, *STOP_RUN, "resume=true")
    resumed.run(resume=True)
    assert loop_counters(resumed) == loop_counters(whole)
    # the pretraining burst, cut or not, trained the same weights on the same samples: the
    # metrics logged after it (at agent step 100, its batch) are the uninterrupted run's
    at_100 = train_rows_at(tmp_path, 100)
    assert at_100 == train_rows_at(whole_out, 100) and at_100["loss_consistency"]


def test_learning_curve_draws_the_training_returns(tmp_path):
    evals = ([0, 100, 200], [1.0, 5.0, 9.0])
    bare = plot_learning_curve(*evals, tmp_path / "bare.png", "t", 0.5, stds=[0.0, 1.0, 1.0])
    dots = plot_learning_curve(
        *evals, tmp_path / "dots.png", "t", 0.5, train_returns=[(50, 2.0), (150, 7.0)]
    )
    assert bare.read_bytes() != dots.read_bytes()


def test_resuming_a_checkpoint_that_counted_env_steps_is_a_clear_error(
    tmp_path, monkeypatch, tiny_loop
):
    loop = tiny_loop(tmp_path)
    old = loop.state_dict()
    del old["step_unit"]  # as checkpoints were before steps counted agent steps
    monkeypatch.setattr(loop, "state_dict", lambda: old)
    loop.save()
    with pytest.raises(CheckpointError, match="counts env \\(physics\\) steps.*version"):
        tiny_loop(tmp_path, "resume=true").run(resume=True)
