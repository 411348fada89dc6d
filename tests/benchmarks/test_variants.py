"""benchmarks/variants.py: a toy benchmark of two-field variants over fake run folders (the
grouping, order, measures, table and figure) and its runs as plain subprocesses (fast)."""

import argparse
import json
import sys

import pytest
from omegaconf import OmegaConf

from benchmarks.variants import Measure, Variants, recipe_command, run_name


def fake_run(root, arm, size, seed, curve, steps=100, cost=None, random=10.0, method="tdmpc"):
    """A run folder as the recipe leaves it: config.yaml, the evaluation CSVs, a cost file."""
    run = root / f"{method}-{arm}-{size}-s{seed}"
    cfg = {"env": "toy/task", "seed": seed, "steps": steps, "env_steps": None}
    cfg |= {"action_repeat": 2, "method": {"name": method}, "arm": arm, "size": size}
    (run / "logs" / "scalars" / "eval").mkdir(parents=True)
    (run / "logs" / "scalars" / "random").mkdir(parents=True)
    OmegaConf.save(OmegaConf.create(cfg), run / "config.yaml")
    scalars = run / "logs" / "scalars"
    (scalars / "eval" / "return.csv").write_text("".join(f"{s},{v}\n" for s, v in curve))
    (scalars / "random" / "return.csv").write_text(f"0,{random}\n")
    if cost is not None:
        (run / "cost.txt").write_text(str(cost))
    return run


def read_cost(run_dir):
    path = run_dir / "cost.txt"
    return float(path.read_text()) if path.is_file() else None


def toy(command=None, figure=False, env_steps=None):
    return Variants(
        name="toy",
        title="Toy",
        units="Toy units.",
        key=("arm", "size"),
        order=("b", "a"),
        fields=lambda cfg: {"arm": str(cfg.arm), "size": int(cfg.size)},
        run_command=command or (lambda args, arm, seed, run_dir: [f"arm={arm}"]),
        columns=[("arm", lambda r: r["arm"]), ("size", lambda r: str(r["size"]))],
        measures=[Measure("cost", read_cost, "cost (k) per seed", 1 / 1000)],
        env_steps=env_steps,
        figure=figure,
    )


def test_rows_group_by_the_key_in_its_order_with_measures_per_seed(tmp_path):
    runs, results = tmp_path / "runs", tmp_path / "out" / "toy.json"
    fake_run(runs, "a", 1, 2, [(50, 10.0), (100, 30.0)], cost=3000)
    fake_run(runs, "a", 1, 1, [(50, 20.0)], cost=1000, random=20.0)  # stopped at 50 of 100
    fake_run(runs, "a", 2, 1, [(100, 5.0)])
    fake_run(runs, "b", 1, 1, [], steps=50)  # not yet evaluated
    fake_run(runs, "c", 1, 1, [(100, 7.0)])  # not in ``order``: after the listed ones
    fake_run(runs, "a", 1, 1, [(100, 1.0)], method="tdmpc2")
    (runs / "not-a-run").mkdir()
    text = toy(figure=True).write_results(runs, results, "a note")
    payload = json.loads(results.read_text())
    assert payload["note"] == "a note" and len(payload["runs"]) == 6
    keys = [(r["method"], r["arm"], r["size"]) for r in payload["rows"]]
    assert keys == [
        ("tdmpc", "b", 1),
        ("tdmpc", "a", 1),
        ("tdmpc", "a", 2),
        ("tdmpc", "c", 1),
        ("tdmpc2", "a", 1),
    ]
    unevaluated, a1 = payload["rows"][:2]
    assert a1["seeds"] == [1, 2] and a1["returns"] == [20.0, 30.0] and a1["cost"] == [1000, 3000]
    assert a1["agent_steps"] == [50, 100] and a1["env_steps"] == [100, 200]
    assert a1["mean_return"] == 25.0 and a1["random_return"] == 15.0 and not a1["finished"]
    assert unevaluated["returns"] == [None] and unevaluated["mean_return"] is None
    assert unevaluated["agent_steps"] == [0] and not unevaluated["finished"]
    assert payload["rows"][2]["finished"] and payload["rows"][2]["cost"] == [None]
    run = next(r for r in payload["runs"] if r["run"] == "tdmpc-a-1-s2")
    assert run["cost"] == 3000 and run["curve"] == [[50, 100, 10.0], [100, 200, 30.0]]
    header, rule, *lines = text.splitlines()
    assert header == (
        "| env | method | arm | size | seeds | agent steps | env steps | return per seed | "
        "mean return | random | cost (k) per seed |"
    )
    assert rule == "|" + "---|" * 11 and len(lines) == 5
    assert (
        lines[0]
        == "| toy/task | tdmpc | b | 1 | 1 | 0 (unfinished) | 0 | s1: - | - | 10.0 | s1: - |"
    )
    assert lines[1] == (
        "| toy/task | tdmpc | a | 1 | 2 | 50-100 (unfinished) | 100-200 | s1: 20.0, s2: 30.0 | "
        "25.0 | 15.0 | s1: 1.0, s2: 3.0 |"
    )
    md = results.with_suffix(".md").read_text()
    assert md.startswith("# Toy\n") and "Toy units.\n\n| env |" in md and "Note: a note" in md
    assert results.with_suffix(".png").is_file()
    toy().write_results(runs, tmp_path / "no_figure" / "toy.json", "")
    assert not (tmp_path / "no_figure" / "toy.png").exists()


def test_the_recipe_command_takes_the_first_length_given_and_resumes(tmp_path):
    assert run_name("dmc/walker-run", "tdmpc", "state+pixels", 3) == (
        "dmc_walker-run-tdmpc-state_pixels-s3"
    )
    args = argparse.Namespace(
        method="tdmpc", env="toy/task", steps=300, env_steps=800, num_threads=2, extra=["a=1"]
    )
    run = tmp_path / "run"
    cmd = recipe_command(args, ["arm=b", "size=2"], 4, run)
    assert cmd[1:3] == ["-m", "tcwm_rl.recipes.tdmpc"] and cmd[-1] == "a=1"
    assert cmd[3:7] == ["method=tdmpc", "env=toy/task", "arm=b", "size=2"]
    assert "seed=4" in cmd and "num_threads=2" in cmd and f"output_dir={run}" in cmd
    assert "env_steps=800" in cmd and "steps=300" not in cmd
    args.env_steps = None
    assert "steps=300" in recipe_command(args, [], 4, run)
    args.steps = None
    assert not any("steps=" in a for a in recipe_command(args, [], 4, run))
    (run / "checkpoint-7").mkdir(parents=True)
    assert recipe_command(args, [], 4, run)[-1] == "resume=true"


def test_run_trains_seed_major_logs_each_command_and_names_a_failure(tmp_path, capsys):
    def command(args, arm, seed, run_dir):  # a stand-in recipe: fails for arm "x"
        code = 1 if arm == "x" else 0
        return [sys.executable, "-c", f"print('ran {arm}'); raise SystemExit({code})"]

    bench = toy(command, env_steps=123)
    args = bench.parser("toy", env="toy/task").parse_args(
        ["--seeds", "1", "2", "--runs-dir", str(tmp_path / "runs"),
         "--results", str(tmp_path / "toy.json")]
    )  # fmt: skip
    assert args.env == "toy/task" and args.method == "tdmpc" and args.num_threads == 1
    bench.run(args, ["a", "b"])
    assert args.env_steps == 123  # the benchmark's length, given neither flag
    order = [line.split(":")[0] for line in capsys.readouterr().out.splitlines()[:4]]
    assert order == ["[toy] a seed 1", "[toy] b seed 1", "[toy] a seed 2", "[toy] b seed 2"]
    log = (tmp_path / "runs" / "toy_task-tdmpc-a-s1" / "benchmark.log").read_text()
    assert log.startswith(f"$ {sys.executable} -c ") and "ran a\n" in log
    bench.run(args, ["a"])  # the same folder again: its log grows
    log = (tmp_path / "runs" / "toy_task-tdmpc-a-s1" / "benchmark.log").read_text()
    assert log.count("ran a\n") == 2
    with pytest.raises(RuntimeError, match=r"exited with 1; the end of .*\n(.|\n)*ran x"):
        bench.train(args, "x", 1)
    with pytest.raises(SystemExit):  # --steps and --env-steps exclude each other
        bench.parser("toy", env="toy/task").parse_args(["--steps", "1", "--env-steps", "2"])
