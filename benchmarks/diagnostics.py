"""Planning-reliability diagnostics across runs: ``tcwm-diagnose`` on each run folder, timed,
and its findings side by side, one column per run. Where runs of different recipes meet on one
env, the same data, lines say which keeps action effects, which drifts and which is
overconfident, read off the numbers.

    python -m benchmarks.diagnostics runs/lewm/tworoom-ens4-s1 runs/tcwm/tworoom-ens4-s1 \
        runs/tdmpc/dmc_cartpole-swingup-state-s1 --extra tasks=50

Each report goes into its run's ``diagnostics/`` folder (``tcwm-diagnose``'s default; with
``--dataset DIR``, another dataset of the goal runs' env, into ``diagnostics-<DIR's name>/``)
and keeps the run's torch threads (its ``num_threads``). Rows merge into
``benchmarks/results/diagnostics.json`` (keyed by run folder, recipe, env and dataset), with a
Markdown table.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from omegaconf import OmegaConf

from benchmarks.goal_success import run_subprocess
from benchmarks.results_file import merge_row, write_table
from tcwm_rl.recipes.goal import GOAL_RECIPES, dataset_dir
from tcwm_rl.recipes.tdmpc_settings import method_name

ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "benchmarks" / "results" / "diagnostics.json"
GAP, RANDOM_GAP = "exploitation gap, planner's plans", "exploitation gap, random plans"


def diagnose_run(run_dir: Path, extra: list[str], dataset: Path | None = None) -> dict:
    """``tcwm-diagnose`` on ``run_dir`` (on its own data, or on ``dataset``: into
    ``diagnostics-<dataset name>/``); its findings, the run's recipe, env and model, and the
    wall seconds and peak memory of the diagnosis (its report's)."""
    out = run_dir / ("diagnostics" if dataset is None else f"diagnostics-{dataset.name}")
    cmd = [sys.executable, "-m", "tcwm_rl.recipes.diagnose", f"run={run_dir}", f"out={out}"]
    run_subprocess([*cmd, *extra, *([f"dataset={dataset}"] if dataset is not None else [])])
    report = json.loads((out / "report.json").read_text())
    cfg = OmegaConf.load(run_dir / "config.yaml")
    recipe = cfg.recipe if cfg.get("recipe") in GOAL_RECIPES else method_name(cfg)
    if dataset is not None:
        data = dataset.name
    else:  # an online run's data is its own
        data = dataset_dir(cfg).name if "dataset" in cfg else f"{recipe} {run_dir.name}'s buffer"
    return {
        "run": run_dir.name,
        "recipe": recipe,
        "env": str(cfg.env),
        "ensemble": int(cfg.model.get("dynamics_ensemble", 1)),
        "dataset": data,
        "extra": extra,
        "trajectories": report["trajectories"],
        "findings": {f["name"]: f["value"] for f in report["findings"]},
        "readings": {f["name"]: f["reading"] for f in report["findings"]},
        "wall_s": report["wall_s"],
        "peak_rss_mb": report["peak_rss_mb"],
    }


def _number(value: float | None) -> str:
    return "-" if value is None else f"{value:.3g}"


def table(rows: list[dict]) -> str:
    """One row per finding, one column per run, the wall time and memory last."""
    names = list(dict.fromkeys(n for r in rows for n in r["findings"]))
    head = " | ".join(f"{r['recipe']} {r['env']}" for r in rows)
    lines = [f"| diagnostic | {head} |", "|---|" + "---|" * len(rows)]
    for label, key in (("run folder", "run"), ("data", "dataset"), ("ensemble K", "ensemble")):
        lines.append(f"| {label} | " + " | ".join(str(r[key]) for r in rows) + " |")
    for name in names:
        cells = " | ".join(_number(r["findings"].get(name)) for r in rows)
        lines.append(f"| {name} | {cells} |")
    lines.append("| diagnosis wall min | " + " | ".join(f"{r['wall_s'] / 60:.1f}" for r in rows))
    lines[-1] += " |"
    lines.append("| peak RSS MB | " + " | ".join(f"{r['peak_rss_mb']:.0f}" for r in rows) + " |")
    return "\n".join(lines)


def _pick(rows: list[dict], name: str, best: str) -> tuple[dict, dict] | None:
    """The best and the worst run by finding ``name`` (``best``: "high" or "low"); None when a
    run lacks it."""
    values = [(r["findings"].get(name), r) for r in rows]
    if any(v is None for v, _ in values):
        return None
    ordered = sorted(values, key=lambda vr: vr[0], reverse=best == "high")
    return ordered[0][1], ordered[-1][1]


def verdicts(rows: list[dict]) -> list[str]:
    """Per env with runs of two or more recipes on one dataset: which keeps action effects
    (action sensitivity higher, intervention ratio nearer 1), which drifts (rollout error
    growth), which is overconfident (calibration lower, planner gap larger)."""
    lines = []
    groups: dict[tuple[str, str], list[dict]] = {}
    for r in rows:
        groups.setdefault((r["env"], r["dataset"]), []).append(r)
    for (env, _), group in groups.items():
        if len({r["recipe"] for r in group}) < 2:
            continue

        def say(name: str, best: str, group: list[dict] = group) -> str:
            picked = _pick(group, name, best)
            if picked is None:
                return f"{name}: not measured for every run"
            top, bottom = picked
            return (
                f"{name} {top['recipe']} {_number(top['findings'][name])} against "
                f"{bottom['recipe']} {_number(bottom['findings'][name])}"
            )

        ratio = "intervention error ratio"
        near_one = [
            (abs(r["findings"][ratio] - 1), r)
            for r in group
            if r["findings"].get(ratio) is not None
        ]
        ratio_line = ""
        if len(near_one) == len(group):
            best = min(near_one, key=lambda vr: vr[0])[1]
            ratio_line = f"; nearest 1 in {ratio}: {best['recipe']}"
        calibration = say("uncertainty calibration", "high")
        excess = [
            f"{r['recipe']} {_number(r['findings'][GAP] - r['findings'][RANDOM_GAP])}"
            for r in group
            if r["findings"].get(GAP) is not None
        ]
        exploits = "planner's gap minus random plans' (> 0: its planner exploits model error; "
        exploits += f"each in its own latent's cost): {', '.join(excess) or 'not measured'}"
        lines += [
            f"- **{env}**, keeps action effects: {say('action sensitivity', 'high')}{ratio_line}.",
            f"- **{env}**, drifts least: {say('rollout error growth per step', 'low')}.",
            f"- **{env}**, overconfidence: {calibration} (higher: its disagreement marks its "
            f"errors); {exploits}.",
        ]
    return lines


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("runs", nargs="+", type=Path, help="run folders of any recipe")
    parser.add_argument("--extra", nargs="*", default=[], help="tcwm-diagnose's key=value")
    parser.add_argument(
        "--dataset", type=Path, default=None, help="goal runs: another dataset of their env"
    )
    parser.add_argument("--results", type=Path, default=RESULTS)
    args = parser.parse_args(argv)
    payload = {}
    for run_dir in args.runs:
        row = diagnose_run(run_dir, args.extra, args.dataset)

        def same(r: dict, row: dict = row) -> bool:
            keys = ("run", "recipe", "env", "dataset")
            return all(r[k] == row[k] for k in keys)

        payload = merge_row(args.results, row, same)
    rows = payload["runs"]
    found = "\n".join(verdicts(rows)) or "- no env with runs of two recipes on one dataset"
    text = f"{table(rows)}\n\nWhere recipes meet on one env and dataset:\n\n{found}"
    print(write_table(args.results, "Planning-reliability diagnostics across runs", payload, text))


if __name__ == "__main__":
    main()
