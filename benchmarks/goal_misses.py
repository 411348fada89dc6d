"""How far from its goal each policy of a goal-reaching evaluation ends, field by field.

For a LeWM or TC-WM run folder (or a ``tcwm-evaluate`` output folder) holding ``eval.json``:
for the planner and the random policy on the same tasks, the median error of the start
state and of the final state to the goal state per state field (the fields of
``benchmarks/latent_neighbours.py``: PushT agent and block in px, block angle in rad), and
the success rate. A field whose final error stays far above the success criterion's
tolerance is what the planner did not steer; next to the latent-neighbour probe of the same
run it shows whether the latent lacked that field or the planner missed it.

    python -m benchmarks.goal_misses --runs runs/bench_goal/lewm/pusht-s1 --label "..."

Rows merge into ``benchmarks/results/goal_misses.json`` (keyed by the folder as given) and a
Markdown table.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch

from benchmarks.latent_neighbours import FIELDS
from benchmarks.results_file import merge_row, write_table

ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "benchmarks" / "results"
POLICIES = ("planner", "random")


def misses(eval_dir: Path) -> dict:
    """The per-field median start and final errors to the goal of each policy's episodes.

    Args:
        eval_dir: a folder holding an ``eval.json`` with per-task ``start_state``,
            ``final_state`` and ``goal_state`` (``tcwm_rl.loops.goal_eval``'s report).

    Returns:
        The row: run, env, episodes, and per policy its success rate and, per field,
        ``start`` and ``final`` median errors.

    Raises:
        SystemExit: if ``eval.json`` is missing or its env has no fields here.
    """
    path = eval_dir / "eval.json"
    if not path.is_file():
        raise SystemExit(f"goal_misses: {path} does not exist; give a run or evaluation folder.")
    report = json.loads(path.read_text())
    if report["env"] not in FIELDS:
        raise SystemExit(
            f"goal_misses: no state fields for env {report['env']!r}; known: {list(FIELDS)}."
        )
    fields = FIELDS[report["env"]]
    row = {"run": eval_dir.as_posix(), "env": report["env"], "policies": {}}
    for policy in POLICIES:
        tasks = report["tasks"][policy]
        goal, start, final = (
            torch.tensor([t[key] for t in tasks], dtype=torch.float64)
            for key in ("goal_state", "start_state", "final_state")
        )
        row["episodes"] = len(tasks)
        row["policies"][policy] = {
            "success_rate": report[policy]["success_rate"],
            "fields": {
                name: {
                    "start": float(field.error(start, goal).median()),
                    "final": float(field.error(final, goal).median()),
                }
                for name, field in fields.items()
            },
        }
    return row


def table(rows: list[dict]) -> str:
    lines = [
        "| run | label | env | field | planner: start -> final (median) | random: start -> final "
        "| planner success | random success | episodes |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        planner, random = (r["policies"][p] for p in POLICIES)
        for name in planner["fields"]:
            p, q = planner["fields"][name], random["fields"][name]
            lines.append(
                f"| {r['run']} | {r.get('label', '')} | {r['env']} | {name} | "
                f"{p['start']:.2f} -> {p['final']:.2f} | {q['start']:.2f} -> {q['final']:.2f} | "
                f"{100 * planner['success_rate']:.0f}% | {100 * random['success_rate']:.0f}% | "
                f"{r['episodes']} |"
            )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--runs", nargs="+", type=Path, required=True, help="eval.json folders")
    parser.add_argument("--label", default="", help="a few words on the runs, for the table")
    parser.add_argument("--results", type=Path, default=RESULTS / "goal_misses.json")
    args = parser.parse_args(argv)
    payload = {}
    for eval_dir in args.runs:
        row = {**misses(eval_dir), "label": args.label}
        payload = merge_row(args.results, row, lambda r, run=row["run"]: r["run"] == run)
    print(
        write_table(
            args.results, "Where goal-reaching episodes end", payload, table(payload["runs"])
        )
    )


if __name__ == "__main__":
    main()
