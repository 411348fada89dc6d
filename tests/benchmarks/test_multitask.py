"""benchmarks/multitask.py: a multi-task run's checkpoint evaluated per task, the trained agent
next to a random policy, a row per task and the mean, with the run's budget."""

import json

import pytest

from tcwm_rl.recipes import tdmpc
from tcwm_rl.recipes.config import compose_config

pytest.importorskip("dm_control")


def test_a_row_per_task_and_the_mean_with_the_budget(tmp_path, tdmpc_tiny):
    from benchmarks import multitask

    run, results = tmp_path / "run", tmp_path / "multitask.json"
    tasks = ["dmc/reacher-easy", "Pendulum-v1"]
    overrides = [
        *tdmpc_tiny, f"env=[{','.join(tasks)}]", "task_dim=8", "action_repeat=8", "steps=250",
        "train.eval_every=250", f"output_dir={run}",
    ]  # fmt: skip
    tdmpc.run(compose_config(tdmpc.CONFIG_DIR, overrides=overrides))
    multitask.main([str(run), "--episodes", "2", "--results", str(results)])
    (row,) = json.loads(results.read_text())["runs"]
    assert [t["task"] for t in row["tasks"]] == tasks
    assert all(t["episodes"] == 2 for t in row["tasks"])
    assert row["agent_steps"] == 250 and row["env_steps"] == 2000 and row["wall_hours"] >= 0
    mean = sum(t["return"] for t in row["tasks"]) / 2
    assert row["return"] == pytest.approx(mean)  # equal episodes per task: the mean of means
    text = results.with_suffix(".md").read_text()
    assert "| dmc/reacher-easy |" in text and "| **mean** |" in text
    multitask.main([str(run), "--from-report", "--results", str(results)])  # same row again
    assert len(json.loads(results.read_text())["runs"]) == 1
