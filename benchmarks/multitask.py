"""Multi-task agent per task (TD-MPC's MT10 table): each task's success and return, the trained
agent's next to a random policy's, from one ``tcwm-tdmpc env=mw/mt10`` (or any task list) run.

    python -m benchmarks.multitask RUN_DIR --episodes 10

Evaluates RUN_DIR's checkpoint (``eval_only``: the planner and a random policy, ``--episodes``
of each task, the run itself untouched but for its ``eval_checkpoint.json``), or with
``--from-report`` reads the ``eval_checkpoint.json`` there. A row per task and the mean over
tasks go to ``benchmarks/results/multitask.json`` (keyed by run) and its Markdown twin, with
the budget the run had: agent and env steps, wall hours.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from omegaconf import OmegaConf
from torchrl.checkpoint import Checkpoint

from benchmarks.results_file import merge_row, write_table
from tcwm_rl.loops import find_checkpoint
from tcwm_rl.recipes import tdmpc

ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "benchmarks" / "results" / "multitask.json"


def evaluate(run_dir: Path, episodes: int) -> dict:
    """``eval_only`` of the run's checkpoint, ``episodes`` of each task; the report."""
    cfg = OmegaConf.load(run_dir / "config.yaml")
    overrides = {"output_dir": str(run_dir), "eval_only": True, "resume": False}
    train = {"video_episodes": 0, "eval_episodes": episodes}
    return tdmpc.evaluate_run(
        OmegaConf.merge(cfg, {**overrides, "progress": False, "train": train})
    )


def summarize(run_dir: Path, report: dict) -> dict:
    """The run's row: its config, budget, and each task's planner and random numbers."""
    cfg = OmegaConf.load(run_dir / "config.yaml")
    loop = Checkpoint.read_component(find_checkpoint(run_dir), "loop")
    planner, rand = report["planner"]["tasks"], report["random"]["tasks"]
    tasks = [
        {
            "task": name,
            "success": row.get("success"),
            "return": row["return"],
            "random_success": rand[name].get("success"),
            "random_return": rand[name]["return"],
            "episodes": row["episodes"],
        }
        for name, row in planner.items()
    ]
    return {
        "run": run_dir.name,
        "env": OmegaConf.to_container(cfg.env) if not isinstance(cfg.env, str) else cfg.env,
        "method": cfg.get("method", {}).get("name", "tdmpc2"),
        "model": cfg.model.name,
        "seed": cfg.seed,
        "agent_steps": report["agent_steps"],
        "env_steps": report["env_steps"],
        "wall_hours": round(loop["wall_seconds"] / 3600, 2),
        "success": report["planner"]["success_rate"],
        "random_success": report["random"]["success_rate"],
        "return": report["planner"]["mean_return"],
        "random_return": report["random"]["mean_return"],
        "tasks": tasks,
    }


def cell(value: float | None, spec: str) -> str:
    return "-" if value is None else format(value, spec)


def table(rows: list[dict]) -> str:
    """One block per run: a line per task, then the mean over tasks."""
    blocks = []
    for r in rows:
        lines = [
            f"**{r['run']}** ({r['method']}, model={r['model']}, seed {r['seed']}): "
            f"{r['agent_steps']} agent steps = {r['env_steps']} env steps in all, "
            f"{r['wall_hours']} h of training\n",
            "| task | success | random success | return | random return | episodes |",
            "|---|---|---|---|---|---|",
        ]
        for t in r["tasks"]:
            lines.append(
                f"| {t['task']} | {cell(t['success'], '.2f')} | "
                f"{cell(t['random_success'], '.2f')} | {t['return']:.1f} | "
                f"{t['random_return']:.1f} | {t['episodes']} |"
            )
        lines.append(
            f"| **mean** | **{cell(r['success'], '.2f')}** | {cell(r['random_success'], '.2f')} "
            f"| {r['return']:.1f} | {r['random_return']:.1f} | |"
        )
        blocks.append("\n".join(lines))
    return "\n\n".join(blocks)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run_dir", type=Path, help="a tcwm-tdmpc multi-task run folder")
    parser.add_argument("--episodes", type=int, default=10, help="evaluation episodes per task")
    parser.add_argument(
        "--from-report", action="store_true", help="read its eval_checkpoint.json, evaluate nothing"
    )
    parser.add_argument("--results", type=Path, default=RESULTS, help="the JSON results file")
    args = parser.parse_args(argv)
    run_dir = args.run_dir.resolve()
    if args.from_report:
        report = json.loads((run_dir / "eval_checkpoint.json").read_text())
    else:
        report = evaluate(run_dir, args.episodes)
    if "tasks" not in report["planner"]:
        raise SystemExit(f"{run_dir}: not a multi-task run (its evaluation has no tasks).")
    row = summarize(run_dir, report)
    payload = merge_row(args.results, row, lambda r: r["run"] == row["run"])
    text = table(payload["runs"])
    print(write_table(args.results, "Multi-task agents per task", payload, text))


if __name__ == "__main__":
    main()
