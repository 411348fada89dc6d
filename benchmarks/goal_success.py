"""Goal-reaching success benchmark: recipes/lewm.py or recipes/tcwm.py per env and seed at
CPU scale (collect, train, LeWM's goal-reaching protocol), with the random policy's success
on the same tasks, the time to collect and to train, time per plan and peak memory.

    python benchmarks/goal_success.py --recipe lewm --envs tworoom --seeds 1
    python benchmarks/goal_success.py --recipe lewm --envs tworoom --extra train.steps=3000
    python benchmarks/goal_success.py --recipe tcwm --envs tworoom --ablations

``--ablations`` (tcwm) runs TC-WM's variants one after another: full, no alignment, no
reconstruction, random projection, MLP projection. Each run is a subprocess of the recipe
(its own output folder under --out); rows merge into
``benchmarks/results/<recipe>_success.json`` and a Markdown table. The issues' budget per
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

from results_file import merge_row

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


def run_one(
    recipe: str, env: str, seed: int, extra: list[str], out: Path, variant: str = ""
) -> dict:
    run_dir = out / recipe / f"{env}-s{seed}{'-' + variant.replace(' ', '_') if variant else ''}"
    cmd = [
        sys.executable,
        str(ROOT / "recipes" / f"{recipe}.py"),
        f"env={env}",
        f"seed={seed}",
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
    report = json.loads((run_dir / "eval.json").read_text())
    return {
        "recipe": recipe,
        "variant": variant,
        "env": env,
        "seed": seed,
        "overrides": extra,
        "success": report["planner"]["success_rate"],
        "ci": [report["planner"]["ci_low"], report["planner"]["ci_high"]],
        "random_success": report["random"]["success_rate"],
        "episodes": report["planner"]["episodes"],
        "plan_s": report["planner"]["median_plan_s"],
        "dataset_s": report["dataset_s"],
        "train_s": report["train_s"],
        "train_updates": report["train_updates"],
        "wall_s": round(wall, 1),
        "peak_rss_mb": round(peak_mb, 1),
    }


def table(rows: list[dict]) -> str:
    lines = [
        "| recipe | variant | env | seed | overrides | success (95% CI) | random | episodes | "
        "plan ms | dataset min | train min (updates) | wall min | peak RSS MB |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r.get('recipe', 'lewm')} | {r.get('variant', '')} | {r['env']} | {r['seed']} | "
            f"{' '.join(r['overrides'])} | "
            f"{100 * r['success']:.0f}% ({100 * r['ci'][0]:.0f}-{100 * r['ci'][1]:.0f}) | "
            f"{100 * r['random_success']:.0f}% | {r['episodes']} | {1000 * r['plan_s']:.0f} | "
            f"{r['dataset_s'] / 60:.1f} | {r['train_s'] / 60:.1f} ({r['train_updates']}) | "
            f"{r['wall_s'] / 60:.1f} | {r['peak_rss_mb']:.0f} |"
        )
    return "\n".join(lines)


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
    args = parser.parse_args()
    if args.ablations and args.recipe != "tcwm":
        parser.error("--ablations is for --recipe tcwm")
    args.results = args.results or RESULTS / f"{args.recipe}_success.json"
    variants = ABLATIONS if args.ablations else {"": []}
    for env in args.envs:
        for seed in args.seeds:
            for variant, overrides in variants.items():
                extra = [*args.extra, *overrides]
                row = run_one(args.recipe, env, seed, extra, args.out, variant)
                row["note"] = args.note

                def same(r: dict, env: str = env, seed: int = seed, extra=extra) -> bool:
                    return r["env"] == env and r["seed"] == seed and r["overrides"] == extra

                payload = merge_row(args.results, row, same)
                print(table([row]), flush=True)
    notes = "".join(
        f"\n- {r['env']} s{r['seed']}: {r['note']}" for r in payload["runs"] if r["note"]
    )
    args.results.with_suffix(".md").write_text(
        f"# {RECIPE_NAMES[args.recipe]} goal-reaching benchmark (CPU scale)\n\n"
        f"Machine: {payload['machine']}\n\n"
        "LeWM's protocol: 50 episodes from held-out dataset states, goal 25 env steps later, "
        f"budget 50 env steps.\n\n{table(payload['runs'])}\n"
        + (f"\nNotes:{notes}\n" if notes else "")
    )
    print(table(payload["runs"]))


if __name__ == "__main__":
    main()
