"""Uncertainty-penalised planning: a goal run trained with ``model.dynamics_ensemble=K``,
planned with ``uncertainty_penalty=BETA`` for each BETA (0 is the plain planner). Each BETA gets
two numbers. The first is the exploitation gap: the realised minus the predicted goal cost of
the plans it picks, on ``--tasks`` goal tasks, against random plans from the same starts. The
second is its goal success on ``--episodes`` episodes of the run's protocol. Both come with
95% intervals. Against the plain planner each row also gets its gap's change, task by task
on the same tasks (a paired interval: it removes what the tasks share, so it resolves a change
the two gaps' own intervals cannot), and its success's change in points.

    python -m benchmarks.uncertainty_penalty runs/lewm/tworoom-ens4-s1 --penalties 0.5 1 2

Every BETA plans on the same tasks, from the same seeds (``--without-plain`` adds penalties to
rows measured before without measuring the plain planner again). The gap is always that of the plain
goal cost: the penalty changes which plans are picked, never how a plan is scored. The
evaluations write under ``--out``; nothing of the run changes. Rows merge into
``benchmarks/results/uncertainty_penalty.json`` (keyed by run and BETA), with a Markdown table.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import torch
from omegaconf import OmegaConf

from benchmarks.results_file import merge_row, write_table
from tcwm_rl.diagnostics import paired_change
from tcwm_rl.modules import DynamicsEnsemble
from tcwm_rl.recipes.diagnose import GoalRun, exploitation, load_goal_run
from tcwm_rl.recipes.goal import evaluate_planner

ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "benchmarks" / "results" / "uncertainty_penalty.json"


def measure(run: GoalRun, name: str, penalty: float, tasks: int, episodes: int, out: Path) -> dict:
    """The gap and the success of the run's planner with ``uncertainty_penalty=penalty``."""
    torch.manual_seed(0)
    start = time.perf_counter()
    gap = exploitation(run.config, run.dataset, run.world_model, run.normalizer, penalty, tasks)
    if isinstance(gap, str):
        raise SystemExit(f"uncertainty_penalty: {name}: {gap}")
    row = {
        "run": name,
        "recipe": run.config.recipe,
        "env": run.config.env,
        "ensemble": int(run.config.model.dynamics_ensemble),
        "penalty": penalty,
        "tasks": gap.tasks,
        "gap": gap.planned,
        "gap_ci": list(gap.planned_ci),
        "gaps": list(gap.planned_gaps),
        "random_gap": gap.random,
        "random_gap_ci": list(gap.random_ci),
        **dict.fromkeys(("success", "success_ci", "random_success", "plan_ms")),
        "episodes": episodes,
    }
    if episodes > 0:  # 0: the gap alone (minutes), the success left for a later row
        torch.manual_seed(0)
        cfg = OmegaConf.merge(
            run.config,
            {"uncertainty_penalty": penalty, "eval": {"episodes": episodes, "videos": 0}},
        )
        report = evaluate_planner(
            cfg, run.world_model, run.dataset, out / f"penalty-{penalty:g}", None, run.normalizer
        )
        planner = report["planner"]
        row.update(
            success=planner["success_rate"],
            success_ci=[planner["ci_low"], planner["ci_high"]],
            random_success=report["random"]["success_rate"],
            plan_ms=1000 * planner["median_plan_s"],
        )
    return {**row, "wall_s": round(time.perf_counter() - start, 1)}


def against_plain(row: dict, rows: list[dict]) -> tuple[str, str]:
    """The row's gap minus the plain planner's, task by task on the same tasks (95% CI), and
    its success minus the plain one's in points; "-" for the plain row or without one."""
    plain = [r for r in rows if r["run"] == row["run"] and r["penalty"] == 0]
    if row["penalty"] == 0 or not plain or len(plain[0].get("gaps", [])) != len(row["gaps"]):
        return "-", "-"
    change, (low, high) = paired_change(row["gaps"], plain[0]["gaps"])
    if row["success"] is None or plain[0]["success"] is None:
        return f"{change:.3g} ({low:.3g} to {high:.3g})", "-"
    points = 100 * (row["success"] - plain[0]["success"])
    return f"{change:.3g} ({low:.3g} to {high:.3g})", f"{points:+.0f}"


def table(rows: list[dict]) -> str:
    lines = [
        "| run | recipe | env | K | penalty | gap, planner (95% CI) | gap, random plans (95% CI) "
        "| gap minus plain's, paired (95% CI) | tasks | success (95% CI) | success minus "
        "plain's, points | random success | episodes | plan ms | wall s |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        change, points = against_plain(r, rows)
        success, random, plan = "-", "-", "-"
        if r["success"] is not None:
            low, high = (100 * v for v in r["success_ci"])
            success = f"{100 * r['success']:.0f}% ({low:.0f}-{high:.0f})"
            random, plan = f"{100 * r['random_success']:.0f}%", f"{r['plan_ms']:.0f}"
        lines.append(
            f"| {r['run']} | {r['recipe']} | {r['env']} | {r['ensemble']} | {r['penalty']:g} | "
            f"{r['gap']:.3g} ({r['gap_ci'][0]:.3g} to {r['gap_ci'][1]:.3g}) | "
            f"{r['random_gap']:.3g} ({r['random_gap_ci'][0]:.3g} to {r['random_gap_ci'][1]:.3g}) "
            f"| {change} | {r['tasks']} | {success} | {points} | {random} | {r['episodes']} | "
            f"{plan} | {r['wall_s']:.0f} |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("run", type=Path, help="a tcwm-lewm / tcwm-tcwm run with an ensemble")
    parser.add_argument("--penalties", nargs="+", type=float, default=[1.0])
    parser.add_argument("--tasks", type=int, default=50, help="goal tasks of the gap")
    parser.add_argument(
        "--episodes", type=int, default=50, help="episodes of the success (0: the gap alone)"
    )
    parser.add_argument("--out", type=Path, default=ROOT / "runs" / "bench_uncertainty")
    parser.add_argument("--results", type=Path, default=RESULTS)
    parser.add_argument(
        "--without-plain",
        action="store_true",
        help="only the --penalties given (the plain planner's row, penalty 0, merged before)",
    )
    args = parser.parse_args(argv)
    if any(p < 0 for p in args.penalties):
        parser.error(f"--penalties must be >= 0, got {args.penalties}")
    run, name = load_goal_run(args.run), args.run.name
    torch.set_num_threads(int(run.config.num_threads))  # the run's, as tcwm-diagnose keeps
    if not isinstance(run.world_model.dynamics.module, DynamicsEnsemble):
        parser.error(
            f"{args.run} has no dynamics ensemble; train it with model.dynamics_ensemble=K (K >= 2)"
        )
    payload = {}
    for penalty in sorted({*args.penalties} | (set() if args.without_plain else {0.0})):
        row = measure(run, name, penalty, args.tasks, args.episodes, args.out / name)

        def same(r: dict, row: dict = row) -> bool:
            return r["run"] == row["run"] and r["penalty"] == row["penalty"]

        payload = merge_row(args.results, row, same)
    title = "Uncertainty-penalised planning: exploitation gap and goal success"
    print(write_table(args.results, title, payload, table(payload["runs"])))


if __name__ == "__main__":
    main()
