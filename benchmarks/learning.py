"""Learning benchmark: TD-MPC2 (recipes/tdmpc.py) on tasks x seeds; wall time, peak memory
and the evaluation return at the end, next to a random policy's.

    python -m benchmarks.learning --envs dmc/cartpole-swingup dmc/reacher-easy --seeds 1 2
    python -m benchmarks.learning --envs mw/reach-v3 --seeds 1 --extra model=1M

Steps are agent steps, TD-MPC2's unit (``--steps`` is the recipe's ``steps``); the tables show
physics steps (agent steps x action_repeat) beside them.
Each run is a subprocess of the recipe (its own output folder under --out); a run folder's
``eval_checkpoint.json`` (``recipes/tdmpc.py ... eval_only=true``) fills the checkpoint-eval
column (``--from-run``); results go to
``benchmarks/results/learning.json`` (merged with earlier rows) and a Markdown table.
"""

from __future__ import annotations

import argparse
import csv
import json
import resource
import subprocess
import sys
import time
from pathlib import Path

from omegaconf import OmegaConf

from benchmarks.results_file import merge_row

ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "benchmarks" / "results"
UNITS = (
    "Steps are agent steps, TD-MPC2's unit: read its published curves at `agent steps` (a row "
    "at 100000 physics steps is at the paper's 50k); `physics steps` = agent steps x "
    "action_repeat."
)


def read_curve(run_dir: Path, name: str) -> list[tuple[int, float]]:
    """``eval/<name>.csv`` as (agent steps, value), one per step: a run resumed from an earlier
    checkpoint logs some steps again, and the later value is the surviving one."""
    path = run_dir / "logs" / "scalars" / "eval" / f"{name}.csv"
    if not path.is_file():
        return []
    with path.open() as f:
        by_step = {int(float(step)): float(value) for step, value in csv.reader(f)}
    return sorted(by_step.items())


def logged_cost(run_dir: Path) -> tuple[float | None, float | None]:
    """(wall seconds, peak RSS MB) at the last evaluation, from the run's own accounting
    (summed over resumed pieces); ``(None, None)`` unless every evaluation logged them (a run
    begun before the loop kept them would undercount)."""
    steps = [s for s, _ in read_curve(run_dir, "return")]
    wall, peak = read_curve(run_dir, "wall_min"), read_curve(run_dir, "peak_rss_mb")
    if not steps or [s for s, _ in wall] != steps or [s for s, _ in peak] != steps:
        return None, None
    return round(wall[-1][1] * 60, 1), peak[-1][1]


def random_scalar(run_dir: Path, name: str) -> float | None:
    """The random policy's ``return`` or ``success`` (logged once at the start of a run)."""
    path = run_dir / "logs" / "scalars" / "random" / f"{name}.csv"
    if not path.is_file():
        return None
    with path.open() as f:
        rows = list(csv.reader(f))
    return float(rows[0][1]) if rows else None


def run_one(env: str, seed: int, steps: int, extra: list[str], out: Path) -> dict:
    run_dir = out / f"{env.replace('/', '_')}-s{seed}"
    cmd = [
        sys.executable,
        "-m",
        "tcwm_rl.recipes.tdmpc",
        f"env={env}",
        f"seed={seed}",
        f"steps={steps}",
        f"output_dir={run_dir}",
        "progress=false",
        *extra,
    ]
    before = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    start = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True)
    wall = time.perf_counter() - start
    peak_mb = max(before, resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss) / 1024
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed:\n{proc.stderr[-3000:]}")
    return summarize(env, seed, steps, extra, run_dir, round(wall, 1), round(peak_mb, 1))


def checkpoint_eval(run_dir: Path) -> dict | None:
    """The summary of ``eval_checkpoint.json`` (``recipes/tdmpc.py eval_only=true``), if any."""
    path = run_dir / "eval_checkpoint.json"
    if not path.is_file():
        return None
    report = json.loads(path.read_text())
    planner, random = report["planner"], report["random"]
    return {
        "agent_steps": report["agent_steps"],
        "env_steps": report["env_steps"],
        "episodes": report["episodes"],
        "mean_return": planner["mean_return"],
        "std_return": planner["std_return"],
        "success_rate": planner["success_rate"],
        "random_mean_return": random["mean_return"],
    }


def summarize(
    env: str,
    seed: int,
    steps: int,
    extra: list[str],
    run_dir: Path,
    wall_s: float | None = None,
    peak_rss_mb: float | None = None,
) -> dict:
    """The row of a finished (or resumed-and-finished) run folder, from its CSV logs and
    ``config.yaml`` (its action_repeat); ``steps`` in agent steps. Wall time and peak memory,
    when not given, from the run's own accounting (``logged_cost``)."""
    if wall_s is None and peak_rss_mb is None:
        wall_s, peak_rss_mb = logged_cost(run_dir)
    action_repeat = OmegaConf.load(run_dir / "config.yaml").action_repeat
    curve = read_curve(run_dir, "return")
    success = read_curve(run_dir, "success")
    last = curve[-1][0] if curve else 0
    return {
        "env": env,
        "seed": seed,
        "steps": steps,
        "action_repeat": action_repeat,
        "overrides": extra,
        "agent_steps_reached": last,
        "env_steps_reached": last * action_repeat,
        "final_return": curve[-1][1] if curve else None,
        "best_return": max(v for _, v in curve) if curve else None,
        "final_success": success[-1][1] if success else None,
        "random_return": random_scalar(run_dir, "return"),
        "random_success": random_scalar(run_dir, "success"),
        "curve": curve,
        "checkpoint_eval": checkpoint_eval(run_dir),
        "wall_s": wall_s,
        "peak_rss_mb": peak_rss_mb,
    }


def reached(row: dict, per_agent_step: int = 1) -> str:
    """``steps``, or ``reached of steps (stopped)`` for a run that did not finish; in agent
    steps, or with ``per_agent_step=action_repeat`` in physics steps."""
    got, asked = row["agent_steps_reached"] * per_agent_step, row["steps"] * per_agent_step
    return str(asked) if got >= asked else f"{got} of {asked} (stopped)"


def kilo(steps: int) -> str:
    return f"{steps / 1000:g}k"


def fmt(value: float | None, scale: float, spec: str) -> str:
    return "-" if value is None else format(value * scale, spec)


def checkpoint_cell(row: dict) -> str:
    """``eval_only`` of the last checkpoint: mean +- std over its episodes, random alongside."""
    ev = row.get("checkpoint_eval")
    if not ev:
        return "-"
    success = "" if ev["success_rate"] is None else f", {100 * ev['success_rate']:.0f}% success"
    return (
        f"{kilo(ev['agent_steps'])} ({kilo(ev['env_steps'])} physics): "
        f"{ev['mean_return']:.0f} +- {ev['std_return']:.0f} "
        f"({ev['episodes']} episodes{success}; random {ev['random_mean_return']:.0f})"
    )


def table(rows: list[dict]) -> str:
    lines = [
        "| env | seed | agent steps | physics steps | overrides | final return | success | random | eval curve (agent steps: return) | checkpoint eval | wall (min) | peak RSS (MB) |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        success = "" if r["final_success"] is None else f"{100 * r['final_success']:.0f}%"
        random = f"{r['random_return']:.1f}"
        if r.get("random_success") is not None:
            random += f" ({100 * r['random_success']:.0f}% success)"
        lines.append(
            f"| {r['env']} | {r['seed']} | {reached(r)} | {reached(r, r['action_repeat'])} | "
            f"{' '.join(r['overrides'])} | {r['final_return']:.1f} | {success} | {random} | "
            f"{', '.join(f'{kilo(s)}: {v:.0f}' for s, v in r['curve'])} | "
            f"{checkpoint_cell(r)} | {fmt(r['wall_s'], 1 / 60, '.1f')} | {fmt(r['peak_rss_mb'], 1, '.0f')} |"
        )
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--envs", nargs="+", default=["dmc/cartpole-swingup"])
    parser.add_argument("--seeds", nargs="+", type=int, default=[1, 2])
    parser.add_argument(
        "--steps", type=int, default=100_000, help="agent steps (TD-MPC2's unit), per run"
    )
    parser.add_argument("--extra", nargs="*", default=[], help="recipe overrides, key=value")
    parser.add_argument("--out", type=Path, default=ROOT / "runs" / "bench_learning")
    parser.add_argument("--results", type=Path, default=RESULTS / "learning.json")
    parser.add_argument("--note", default="", help="how the rows were run (shared machine, ...)")
    parser.add_argument(
        "--from-run",
        type=Path,
        default=None,
        help="summarize this finished run folder (e.g. one continued with resume=true) "
        "instead of starting runs; needs exactly one --envs and --seeds",
    )
    args = parser.parse_args()
    for env in args.envs:
        for seed in args.seeds:
            if args.from_run is not None:
                row = summarize(env, seed, args.steps, args.extra, args.from_run)
            else:
                row = run_one(env, seed, args.steps, args.extra, args.out)
            row["note"] = args.note

            def same(r: dict, env: str = env, seed: int = seed) -> bool:
                return (
                    r["env"] == env
                    and r["seed"] == seed
                    and r["steps"] == args.steps
                    and r["overrides"] == args.extra
                )

            payload = merge_row(args.results, row, same)
            print(table([row]), flush=True)
    md = args.results.with_suffix(".md")
    notes = "".join(
        f"\n- {r['env']} s{r['seed']}: {r['note']}" for r in payload["runs"] if r.get("note")
    )
    md.write_text(
        f"# TD-MPC2 learning benchmark\n\nMachine: {payload['machine']}\n\n{UNITS}\n\n"
        f"{table(payload['runs'])}\n" + (f"\nNotes:{notes}\n" if notes else "")
    )
    print(table(payload["runs"]))


if __name__ == "__main__":
    main()
