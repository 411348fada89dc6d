"""Goal-reaching success benchmark: recipes/lewm.py or recipes/tcwm.py per env and seed at
CPU scale (collect, train, LeWM's goal-reaching protocol), with the random policy's success
on the same tasks, the time to collect and to train, time per plan and peak memory.

    python -m benchmarks.goal_success --recipe lewm --envs tworoom --seeds 1
    python -m benchmarks.goal_success --recipe lewm --envs tworoom --extra train.steps=3000
    python -m benchmarks.goal_success --recipe tcwm --envs tworoom --ablations
    python -m benchmarks.goal_success --envs tworoom --extra train.steps=3000 \
        --reevaluate eval.tasks_dataset=runs/datasets/tworoom-64px-fs5-n800-s0

``--ablations`` (tcwm) runs TC-WM's variants one after another: full, no alignment, no
reconstruction, random projection, MLP projection. Each run is a subprocess of the recipe
(its own output folder under --out); rows merge into
``benchmarks/results/<recipe>_success.json`` and a Markdown table. ``--reevaluate`` trains
nothing: it evaluates the finished run folders again with recipes/evaluate.py (say, on
another dataset's tasks, to compare models trained on different data on one task set); give
the same ``--extra`` as the training run so the row names it. The issues' budget per
env: a dataset collected in at most 15 minutes, training in at most 60 minutes.
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time
from pathlib import Path

from benchmarks.results_file import merge_row

ROOT = Path(__file__).resolve().parent.parent
RECIPE_NAMES = {"lewm": "LeWM", "tcwm": "TC-WM"}
RESULTS = ROOT / "benchmarks" / "results"


RECIPES = ("lewm", "tcwm")
ABLATIONS = {
    "full": [],
    "no alignment": ["loss.align_coef=0"],
    "no reconstruction": ["loss.rec_coef=0"],
    "random projection": ["model.projection=random"],
    "MLP projection": ["model.projection=mlp"],
}


def run_dir_of(out: Path, recipe: str, env: str, seed: int, variant: str = "") -> Path:
    return out / recipe / f"{env}-s{seed}{'-' + variant.replace(' ', '_') if variant else ''}"


def run_subprocess(cmd: list[str]) -> tuple[float, float]:
    """Run ``cmd``; (wall seconds, peak RSS MB of the children so far)."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    start = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True)
    wall = time.perf_counter() - start
    peak_mb = max(before, resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss) / 1024
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed:\n{proc.stderr[-3000:]}")
    return round(wall, 1), round(peak_mb, 1)


def run_one(
    recipe: str,
    env: str,
    seed: int,
    extra: list[str],
    out: Path,
    variant: str = "",
    reevaluate: list[str] | None = None,
) -> dict:
    """Train and evaluate with the recipe; or, with ``reevaluate`` overrides, evaluate the
    finished run folder again (recipes/evaluate.py, e.g. on another dataset's tasks) and
    keep its training numbers."""
    run_dir = run_dir_of(out, recipe, env, seed, variant)
    if reevaluate is None:
        cmd = [sys.executable, "-m", f"tcwm_rl.recipes.{recipe}", f"env={env}"]
        cmd += [f"seed={seed}", f"output_dir={run_dir}", "progress=false", *extra]
        wall, peak_mb = run_subprocess(cmd)
        report = trained = json.loads((run_dir / "eval.json").read_text())
    else:
        eval_dir = run_dir / ("evaluate-" + "-".join(o.rpartition("/")[2] for o in reevaluate))
        cmd = [sys.executable, "-m", "tcwm_rl.recipes.evaluate", f"run={run_dir}"]
        run_subprocess([*cmd, f"out={eval_dir}", *reevaluate])
        trained = json.loads((run_dir / "eval.json").read_text())
        report = json.loads((eval_dir / "eval.json").read_text())
        wall, peak_mb = None, None  # the training run's: not measured by a re-evaluation
    return {
        "recipe": recipe,
        "variant": variant,
        "env": env,
        "seed": seed,
        "criterion": SUCCESS_CRITERION.get(env, "the env's"),
        "overrides": [*extra, *(reevaluate or [])],
        "success": report["planner"]["success_rate"],
        "ci": [report["planner"]["ci_low"], report["planner"]["ci_high"]],
        "random_success": report["random"]["success_rate"],
        "held_at_start": report["planner"].get("held_at_start"),
        "episodes": report["planner"]["episodes"],
        "plan_s": report["planner"]["median_plan_s"],
        "dataset_s": trained["dataset_s"],
        "train_s": trained["train_s"],
        "train_updates": trained["train_updates"],
        "wall_s": wall,
        "peak_rss_mb": peak_mb,
    }


# What "success" meant in a row: each env's is stable-worldmodel's since the rows that say
# "old, lenient" (PushT: the block position alone; TwoRoom: radius 0.08; Reacher: fingertip).
SUCCESS_CRITERION = {
    "pusht": "agent + block (reference)",
    "tworoom": "16 px of 224 (reference)",
    "reacher": "joints 0.05 rad (reference)",
}


def _or_dash(value: object) -> str:
    return "-" if value is None else str(value)


def table(rows: list[dict]) -> str:
    lines = [
        "| recipe | variant | env | seed | overrides | success criterion | success (95% CI) "
        "| random | held at start | episodes | plan ms | dataset min | train min (updates) "
        "| wall min | peak RSS MB |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r.get('recipe', 'lewm')} | {r.get('variant', '')} | {r['env']} | {r['seed']} | "
            f"{' '.join(r['overrides'])} | {r.get('criterion', '-')} | "
            f"{100 * r['success']:.0f}% ({100 * r['ci'][0]:.0f}-{100 * r['ci'][1]:.0f}) | "
            f"{100 * r['random_success']:.0f}% | {_or_dash(r.get('held_at_start'))} | "
            f"{r['episodes']} | {1000 * r['plan_s']:.0f} | "
            f"{r['dataset_s'] / 60:.1f} | {r['train_s'] / 60:.1f} ({r['train_updates']}) | "
            f"{'-' if r['wall_s'] is None else format(r['wall_s'] / 60, '.1f')} | "
            f"{'-' if r['peak_rss_mb'] is None else format(r['peak_rss_mb'], '.0f')} |"
        )
    return "\n".join(lines)


def write_markdown(path: Path, recipe: str, payload: dict) -> None:
    """The results table of ``payload`` (``{"machine", "runs"}``) with each run's note and,
    where it is not the file's, the machine it ran on."""
    notes = ""
    for r in payload["runs"]:
        machine = r.get("machine", payload["machine"])
        remarks = [r["note"]] if r["note"] else []
        remarks += [f"machine: {machine}"] if machine != payload["machine"] else []
        notes += f"\n- {r['env']} s{r['seed']}: {'; '.join(remarks)}" if remarks else ""
    path.write_text(
        f"# {RECIPE_NAMES[recipe]} goal-reaching benchmark (CPU scale)\n\n"
        f"Machine: {payload['machine']}\n\n"
        "50 episodes, goal 25 env steps later in the same episode, budget 50 env steps. "
        "Our protocol (no eval.* override): starts at random states of held-out episodes, a "
        "solve every block from 3 frames. The reference's (`eval.task_source=dataset "
        "eval.receding_horizon=5 eval.history=1 eval.seed=42`): starts at random rows of the "
        "whole dataset, 2 solves per episode, each from 1 frame. The random policy acts on "
        f"the same tasks.\n\n{table(payload['runs'])}\n" + (f"\nNotes:{notes}\n" if notes else "")
    )


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--recipe", choices=RECIPES, default="lewm")
    parser.add_argument("--ablations", action="store_true", help="tcwm: run its five variants")
    parser.add_argument("--envs", nargs="+", default=["tworoom"])
    parser.add_argument("--seeds", nargs="+", type=int, default=[1])
    parser.add_argument("--extra", nargs="*", default=[], help="recipe overrides, key=value")
    parser.add_argument("--out", type=Path, default=ROOT / "runs" / "bench_goal")
    parser.add_argument("--results", type=Path, default=None, help="<recipe>_success.json")
    parser.add_argument("--note", default="")
    parser.add_argument(
        "--reevaluate",
        nargs="+",
        default=None,
        metavar="KEY=VALUE",
        help="do not train: evaluate the finished run folders under --out again with these "
        "overrides (e.g. eval.tasks_dataset=DIR); rows keep the runs' training numbers",
    )
    args = parser.parse_args()
    if args.ablations and args.recipe != "tcwm":
        parser.error("--ablations is for --recipe tcwm")
    args.results = args.results or RESULTS / f"{args.recipe}_success.json"
    variants = ABLATIONS if args.ablations else {"": []}
    for env in args.envs:
        for seed in args.seeds:
            for variant, overrides in variants.items():
                extra = [*args.extra, *overrides]
                row = run_one(args.recipe, env, seed, extra, args.out, variant, args.reevaluate)
                extra = row["overrides"]
                row["note"] = args.note

                def same(r: dict, env: str = env, seed: int = seed, extra=extra) -> bool:
                    return r["env"] == env and r["seed"] == seed and r["overrides"] == extra

                payload = merge_row(args.results, row, same)
                print(table([row]), flush=True)
    write_markdown(args.results.with_suffix(".md"), args.recipe, payload)
    print(table(payload["runs"]))


if __name__ == "__main__":
    main()
