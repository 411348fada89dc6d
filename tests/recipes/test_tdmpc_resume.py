"""A recipe run that stops and resumes continues its counters, buffer and trajectories."""

import json
import re
import signal
import subprocess
import sys
import time

import pytest
import torch

from tcwm_rl.data import DEFAULT_TRAJ_KEY, read_buffer
from tcwm_rl.loops import find_checkpoint, load_checkpoint
from tcwm_rl.recipes import tdmpc
from tcwm_rl.recipes.config import compose_config


def test_resume_continues_counters_buffer_and_trajectory_ids(tmp_path, tdmpc_tiny):
    first = compose_config(
        tdmpc.CONFIG_DIR, overrides=[*tdmpc_tiny, "steps=200", f"output_dir={tmp_path}"]
    )
    tdmpc.run(first)
    meta = {"recipe": "tdmpc", "env": "Pendulum-v1"}
    before = load_checkpoint(tmp_path, meta)
    assert before["loop"]["agent_steps"] == 200
    assert before["loop"]["wall_seconds"] > 0 and before["loop"]["peak_rss_mb"] > 50
    returns_csv = tmp_path / "logs" / "scalars" / "eval" / "return.csv"
    with returns_csv.open("a") as f:
        f.write("300,0.0\n")  # logged after the checkpoint by a run killed later
    resumed = compose_config(
        tdmpc.CONFIG_DIR,
        overrides=[*tdmpc_tiny, "steps=400", f"output_dir={tmp_path}", "resume=true"],
    )
    evals = tdmpc.run(resumed)
    logged_steps = [int(line.split(",")[0]) for line in returns_csv.read_text().split()]
    assert logged_steps == [200, 400]  # agent steps; the killed run's row past 200 is gone
    after = load_checkpoint(tmp_path, meta)
    assert after["loop"]["agent_steps"] == 400
    assert [(e["agent_steps"], e["env_steps"]) for e in evals] == [(200, 400), (400, 800)]
    assert after["updater"]["num_updates"] > before["updater"]["num_updates"]
    traj = read_buffer(after["replay_buffer"])[DEFAULT_TRAJ_KEY]
    assert traj.shape == (400,)
    assert torch.all(traj[200:].min() > traj[:200].max())  # the resumed part got new ids
    # wall time adds up over the two pieces; the benchmark reads it from the eval logs
    assert after["loop"]["wall_seconds"] > before["loop"]["wall_seconds"]
    assert evals[1]["wall_min"] * 60 > before["loop"]["wall_seconds"] - 0.01
    from benchmarks import learning

    row = learning.summarize("Pendulum-v1", 1, 400, [], tmp_path)
    assert (row["agent_steps_reached"], row["env_steps_reached"]) == (400, 800)
    assert row["wall_s"] == pytest.approx(evals[1]["wall_min"] * 60, abs=0.01)
    assert row["peak_rss_mb"] == evals[1]["peak_rss_mb"]
    (tmp_path / "logs" / "scalars" / "eval" / "wall_min.csv").write_text("400,1.0\n")
    assert learning.summarize("Pendulum-v1", 1, 400, [], tmp_path)["wall_s"] is None


def test_resume_refuses_a_checkpoint_of_another_env(tmp_path, tdmpc_tiny):
    cfg = compose_config(
        tdmpc.CONFIG_DIR, overrides=[*tdmpc_tiny, "steps=200", f"output_dir={tmp_path}"]
    )
    tdmpc.run(cfg)
    checkpoint = find_checkpoint(tmp_path)
    stamp = (checkpoint / "manifest.json").stat().st_mtime_ns
    other = compose_config(
        tdmpc.CONFIG_DIR,
        overrides=[
            *tdmpc_tiny,
            "env=MountainCarContinuous-v0",
            "steps=400",
            f"output_dir={tmp_path}",
            "resume=true",
        ],
    )
    with pytest.raises(
        Exception, match="env='Pendulum-v1' but this run has env='MountainCarContinuous-v0'"
    ):
        tdmpc.run(other)
    assert find_checkpoint(tmp_path) == checkpoint
    assert (checkpoint / "manifest.json").stat().st_mtime_ns == stamp


def test_a_success_env_logs_the_random_policys_success_and_the_benchmark_reads_it(
    tmp_path, monkeypatch, tdmpc_tiny
):
    cfg = compose_config(
        tdmpc.CONFIG_DIR,
        overrides=[*tdmpc_tiny, "env=mw/reach-v3", "steps=200", f"output_dir={tmp_path}"],
    )
    tdmpc.run(cfg)
    random_dir = tmp_path / "logs" / "scalars" / "random"
    assert {p.name for p in random_dir.iterdir()} == {"return.csv", "success.csv"}
    from benchmarks import learning

    row = learning.summarize("mw/reach-v3", 1, 200, [], tmp_path)
    assert row["random_success"] in (0.0, 1.0)  # one evaluation episode
    assert row["final_success"] is not None
    assert "% success)" in learning.table([row])


def test_eval_only_evaluates_the_checkpoint_and_writes_nothing_else(tmp_path, tdmpc_tiny):
    train = compose_config(
        tdmpc.CONFIG_DIR, overrides=[*tdmpc_tiny, "steps=200", f"output_dir={tmp_path}"]
    )
    tdmpc.run(train)
    checkpoint = find_checkpoint(tmp_path)
    stamp = (checkpoint / "manifest.json").stat().st_mtime_ns
    config_text = (tmp_path / "config.yaml").read_text()
    saved = load_checkpoint(checkpoint, {"recipe": "tdmpc"})["updater"]["loss"]
    overrides = [*tdmpc_tiny, "train.eval_episodes=2", f"output_dir={tmp_path}", "eval_only=true"]
    cfg = compose_config(tdmpc.CONFIG_DIR, overrides=overrides)

    loop = tdmpc.build(cfg)
    report = loop.evaluate_checkpoint(cfg.train.eval_episodes)
    loaded = loop.updater.loss.state_dict()
    assert saved.keys() == loaded.keys()
    assert all(torch.equal(saved[k], loaded[k]) for k in saved)  # the trained weights planned
    assert report["agent_steps"] == 200 and report["env_steps"] == 400 and report["episodes"] == 2
    for name in ("planner", "random"):
        assert len(report[name]["returns"]) == 2
        assert report[name]["mean_return"] == pytest.approx(sum(report[name]["returns"]) / 2)
    written = json.loads((tmp_path / "eval_checkpoint.json").read_text())
    assert written["planner"]["returns"] == report["planner"]["returns"]

    tdmpc.main(overrides)  # the recipe's entry point: seeded, so the same episodes again
    again = json.loads((tmp_path / "eval_checkpoint.json").read_text())
    assert again["planner"]["returns"] == report["planner"]["returns"]
    assert find_checkpoint(tmp_path) == checkpoint
    assert (checkpoint / "manifest.json").stat().st_mtime_ns == stamp
    assert (tmp_path / "config.yaml").read_text() == config_text

    from benchmarks import learning  # the benchmark's row carries the checkpoint evaluation

    row = learning.summarize("Pendulum-v1", 1, 200, [], tmp_path)
    assert row["checkpoint_eval"]["episodes"] == 2
    assert row["checkpoint_eval"]["mean_return"] == pytest.approx(report["planner"]["mean_return"])
    assert "| 200 | 400 |" in learning.table([row])  # agent steps, physics steps
    assert "0.2k (0.4k physics): " in learning.table([row])
    assert "(2 episodes; random " in learning.table([row])


def test_eval_only_without_a_checkpoint_or_with_resume_says_so(tmp_path, capsys, tdmpc_tiny):
    base = [*tdmpc_tiny, f"output_dir={tmp_path}", "eval_only=true"]
    with pytest.raises(FileNotFoundError, match="eval_only=true but .* holds no checkpoint"):
        tdmpc.train_or_evaluate(compose_config("tdmpc", overrides=base))
    for argv, message in (
        (base, "eval_only=true but .* holds no checkpoint"),
        ([*base, "resume=true"], "eval_only=true and resume=true"),
    ):
        with pytest.raises(SystemExit) as exit_info:  # the command line: a message, exit 2
            tdmpc.main(argv)
        assert exit_info.value.code == 2
        assert re.search(message, capsys.readouterr().err)
    assert not any(tmp_path.iterdir())  # nothing written, hydra's record neither


@pytest.mark.slow  # a second Python process: its imports alone take 10-20 s here
def test_sigterm_mid_run_saves_exits_143_and_resume_ends_as_an_uninterrupted_run(
    tmp_path, tdmpc_tiny
):
    run = [*tdmpc_tiny, "steps=300", "train.checkpoint_every=40", "train.eval_every=100"]
    whole = tdmpc.build(
        compose_config(tdmpc.CONFIG_DIR, overrides=[*run, f"output_dir={tmp_path / 'whole'}"])
    )
    whole.run()

    out = tmp_path / "stopped"
    command = [sys.executable, "-m", "tcwm_rl.recipes.tdmpc", *run, f"output_dir={out}"]
    process = subprocess.Popen(command, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 300
    while not list(out.glob("checkpoint-*")):  # the first checkpoint: inside the loop
        assert process.poll() is None and time.monotonic() < deadline, process.stderr.read()
        time.sleep(0.02)
    process.send_signal(signal.SIGTERM)
    _, err = process.communicate(timeout=300)
    assert process.returncode == 143, err[-3000:]  # 128 + SIGTERM: stopped, not finished
    assert "SIGTERM: the run saves a checkpoint and stops" in err
    meta = {"recipe": "tdmpc", "env": "Pendulum-v1"}
    stopped_at = load_checkpoint(out, meta)["loop"]["agent_steps"]
    assert 40 <= stopped_at < 300  # mid-run, at a batch boundary
    assert f"stopped at {stopped_at} agent steps" in err and "resume=true continues it" in err
    assert not (out / "learning_curve.png").exists()  # the resumed run draws it

    resumed = tdmpc.build(
        compose_config(tdmpc.CONFIG_DIR, overrides=[*run, f"output_dir={out}", "resume=true"])
    )
    evals = resumed.run(resume=True)
    assert [(e["agent_steps"], e["env_steps"]) for e in evals] == [
        (e["agent_steps"], e["env_steps"]) for e in whole.state.evals
    ]
    assert resumed.updater.num_updates == whole.updater.num_updates
    assert len(resumed.buffer) == len(whole.buffer) == 300
    for name in ("last_eval", "last_checkpoint", "updates_due", "pretrained"):
        assert getattr(resumed.state, name) == getattr(whole.state, name), name
    logged = (out / "logs" / "scalars" / "eval" / "env_steps.csv").read_text().split()
    assert [int(row.split(",")[0]) for row in logged] == [100, 200, 300]  # each once
    assert (out / "learning_curve.png").is_file()
