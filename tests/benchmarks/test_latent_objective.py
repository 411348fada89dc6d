"""benchmarks/latent_objective.py: the summary of run folders (fake ones, fast) and a tiny real
run of two objectives through the recipe, continued with resume=true (slow)."""

import argparse
import json

import pytest
from omegaconf import OmegaConf


def fake_run(root, objective, seed, curve, repeat=8, env_steps=400, random=10.0):
    """A run folder as the recipe leaves it: config.yaml and the evaluation CSVs."""
    run = root / f"dmc_cartpole-swingup-tdmpc-{objective}-s{seed}"
    cfg = {
        "env": "dmc/cartpole-swingup",
        "seed": seed,
        "steps": 100000,
        "env_steps": env_steps,
        "action_repeat": repeat,
        "method": {"name": "tdmpc"},
        "loss": {"latent_objective": objective},
    }
    (run / "logs" / "scalars" / "eval").mkdir(parents=True)
    (run / "logs" / "scalars" / "random").mkdir(parents=True)
    OmegaConf.save(OmegaConf.create(cfg), run / "config.yaml")
    rows = "".join(f"{step},{value}\n" for step, value in curve)
    (run / "logs" / "scalars" / "eval" / "return.csv").write_text(rows)
    (run / "logs" / "scalars" / "random" / "return.csv").write_text(f"0,{random}\n")
    return run


def test_from_runs_summarises_the_last_evaluation_over_seeds(tmp_path):
    from benchmarks import latent_objective
    from benchmarks.variants import mean_curve

    runs, results = tmp_path / "runs", tmp_path / "results" / "latent_objective.json"
    fake_run(runs, "consistency", 1, [(25, 100.0), (50, 300.0)])
    fake_run(runs, "consistency", 2, [(25, 200.0), (50, 500.0)], random=20.0)
    fake_run(runs, "none", 1, [(25, 50.0)])  # stopped at 200 of 400 env steps
    (runs / "not-a-run").mkdir()
    latent_objective.main(["--from-runs", "--runs-dir", str(runs), "--results", str(results)])
    payload = json.loads(results.read_text())
    consistency, none = payload["rows"]  # the objectives in LATENT_OBJECTIVES' order
    assert consistency["objective"] == "consistency" and consistency["seeds"] == [1, 2]
    assert consistency["returns"] == [300.0, 500.0] and consistency["mean_return"] == 400.0
    assert consistency["agent_steps"] == [50, 50] and consistency["env_steps"] == [400, 400]
    assert consistency["finished"] and consistency["random_return"] == 15.0
    assert none["mean_return"] == 50.0 and not none["finished"]
    assert len(payload["runs"]) == 3 and payload["runs"][0]["curve"][0] == [25, 200, 100.0]
    md = results.with_suffix(".md").read_text()
    row = "| dmc/cartpole-swingup | tdmpc | consistency | 2 | 50 | 400 | s1: 300.0, s2: 500.0 |"
    assert f"{row} 400.0 | 15.0 |" in md
    assert "| none | 1 | 25 (unfinished) | 200 |" in md
    assert results.with_suffix(".png").is_file()
    assert mean_curve([r for r in payload["runs"] if r["objective"] == "consistency"]) == [
        (200, 150.0),
        (400, 400.0),
    ]


def test_a_run_with_a_checkpoint_is_continued_with_resume(tmp_path):
    from benchmarks import latent_objective

    args = argparse.Namespace(
        method="tdmpc", env="dmc/cartpole-swingup", steps=None, env_steps=800,
        num_threads=1, extra=["batch_size=8"],
    )  # fmt: skip
    run = tmp_path / "run"
    fresh = latent_objective.run_command(args, "contrastive", 3, run)
    assert "loss.latent_objective=contrastive" in fresh and "env_steps=800" in fresh
    assert "seed=3" in fresh and "num_threads=1" in fresh and fresh[-1] == "batch_size=8"
    (run / "checkpoint-100").mkdir(parents=True)
    assert latent_objective.run_command(args, "contrastive", 3, run)[-1] == "resume=true"


@pytest.mark.slow
def test_a_tiny_benchmark_runs_and_resumes_through_the_recipe(tmp_path, tdmpc_tiny):
    from benchmarks import latent_objective

    runs, results = tmp_path / "runs", tmp_path / "latent_objective.json"
    extra = [e for e in tdmpc_tiny if not e.startswith("num_threads")]
    extra += ["action_repeat=2", "train.frames_per_batch=4", "train.eval_every=100"]

    def bench(steps):
        latent_objective.main(
            ["--env", "Pendulum-v1", "--objectives", "reconstruction", "none", "--seeds", "1",
             "--steps", str(steps), "--runs-dir", str(runs), "--results", str(results),
             "--extra", *extra]
        )  # fmt: skip
        return json.loads(results.read_text())["rows"]

    rows = bench(200)
    assert [r["objective"] for r in rows] == ["reconstruction", "none"]
    assert all(r["agent_steps"] == [200] and r["env_steps"] == [400] for r in rows)
    rows = bench(300)  # the same folders, continued
    assert all(r["agent_steps"] == [300] and r["env_steps"] == [600] for r in rows)
    assert all(r["finished"] and r["returns"][0] is not None for r in rows)
    commands = [
        line
        for line in (runs / "Pendulum-v1-tdmpc-none-s1" / "benchmark.log").read_text().splitlines()
        if line.startswith("$ ")
    ]
    assert len(commands) == 2 and commands[1].endswith("resume=true")
    assert "resume=true" not in commands[0]
