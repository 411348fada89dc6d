"""Training throughput of the offline recipes on several processes: ``torchrun`` with N DDP
ranks at 1 thread each against one process at N threads (the honest comparison on N cores)
and at 1 thread (the rank's own speed without DDP), on the same dataset and updates.

    python -m benchmarks.ddp_throughput --recipe lewm --updates 300
    python -m benchmarks.ddp_throughput --recipe tcwm --extra env=pusht

Each setting trains a fresh run folder for ``--updates`` updates (``train.log_every`` every
``--log-every``); its speed is the median of the loop's ``train/update_s`` (wall seconds per
update, saves included) over the log intervals after the first. Samples per second count the
global batch: ranks x ``batch_size`` windows per update. The DDP share is the rank's update
time beyond the 1-thread process's: what the gradient all-reduce, the SIGReg/InfoNCE
collectives and waiting for the slower rank add. Run it with nothing else on the cores. Rows
merge into ``benchmarks/results/ddp_throughput.json`` (keyed by recipe, setting and extra),
with a Markdown table.
"""

from __future__ import annotations

import argparse
import csv
import shutil
import statistics
import sys
from pathlib import Path

from benchmarks.goal_success import run_subprocess
from benchmarks.results_file import merge_row_by, write_table

ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "benchmarks" / "results" / "ddp_throughput.json"
# what each run leaves out: evaluation, videos and mid-run checkpoints
QUIET = ["eval.episodes=2", "eval.videos=0", "progress=false"]


def settings(ranks: int) -> list[tuple[str, int, int]]:
    """``(name, processes, threads each)`` of the compared runs."""
    return [
        (f"1 process, {ranks} threads", 1, ranks),
        ("1 process, 1 thread", 1, 1),
        (f"{ranks} DDP processes, 1 thread each", ranks, 1),
    ]


def update_seconds(run_dir: Path) -> float:
    """The median wall seconds per update of a run's log intervals after the first."""
    path = run_dir / "logs" / "scalars" / "train" / "update_s.csv"
    with path.open() as f:
        values = [float(row[1]) for row in csv.reader(f) if row and row[0] != "step"]
    if len(values) < 2:
        raise SystemExit(
            f"ddp_throughput: {path} holds {len(values)} interval(s); raise --updates or "
            "lower --log-every for 2 or more"
        )
    return statistics.median(values[1:])


def measure(
    recipe: str, name: str, procs: int, threads: int, args: argparse.Namespace, out: Path
) -> dict:
    """Train one setting; its per-update time and samples per second."""
    run_dir = out / name.replace(" ", "_").replace(",", "")
    shutil.rmtree(run_dir, ignore_errors=True)
    launch = [sys.executable, "-m", "tcwm_rl"]
    if procs > 1:
        launch = [sys.executable, "-m", "torch.distributed.run", f"--nproc_per_node={procs}"]
        launch += ["-m", "tcwm_rl"]
    overrides = [  # after --extra: the settings measured win
        *args.extra,
        f"num_threads={threads}",
        f"train.steps={args.updates}",
        f"train.log_every={args.log_every}",
        f"train.checkpoint_every={args.updates}",
        f"batch_size={args.batch_size}",
        f"dataset.path={args.dataset}",
        f"output_dir={run_dir}",
        *QUIET,
    ]
    wall, peak = run_subprocess([*launch, recipe, *overrides])
    seconds = update_seconds(run_dir)
    return {
        "recipe": recipe,
        "setting": name,
        "processes": procs,
        "threads": threads,
        "extra": args.extra,
        "updates": args.updates,
        "batch_per_rank": args.batch_size,
        "update_ms": round(1000 * seconds, 2),
        "samples_per_s": round(procs * args.batch_size / seconds, 1),
        "wall_s": wall,
        "peak_rss_mb": peak,
        "command": command(args),
    }


def command(args: argparse.Namespace) -> str:
    """The benchmark's command line of a row (its folders left out)."""
    words = ["python -m benchmarks.ddp_throughput", f"--recipe {args.recipe}"]
    words += [f"--ranks {args.ranks}", f"--updates {args.updates}"]
    words += [f"--log-every {args.log_every}", f"--batch-size {args.batch_size}"]
    return " ".join(words + ([f"--extra {' '.join(args.extra)}"] if args.extra else []))


def table(rows: list[dict]) -> str:
    lines = [
        "| recipe | setting | extra | batch per rank | update ms (per rank) | samples/s "
        "| vs 1 process at as many threads | DDP share of a rank's update | updates | wall s |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        group = [o for o in rows if o["recipe"] == r["recipe"] and o["extra"] == r["extra"]]
        many = [o for o in group if o["processes"] == 1 and o["threads"] == r["processes"]]
        one = [o for o in group if o["processes"] == 1 and o["threads"] == 1]
        ratio = f"{r['samples_per_s'] / many[0]['samples_per_s']:.2f}x" if many else "-"
        share = "-"
        if r["processes"] > 1 and one:
            share = f"{100 * (1 - one[0]['update_ms'] / r['update_ms']):.0f}%"
        lines.append(
            f"| {r['recipe']} | {r['setting']} | {' '.join(r['extra']) or '-'} | "
            f"{r['batch_per_rank']} | {r['update_ms']:.1f} | {r['samples_per_s']:.0f} | "
            f"{ratio if r['processes'] > 1 else '-'} | {share} | {r['updates']} | "
            f"{r['wall_s']:.0f} |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--recipe", choices=("lewm", "tcwm"), default="lewm")
    parser.add_argument("--ranks", type=int, default=2, help="DDP processes (and cores)")
    parser.add_argument("--updates", type=int, default=300)
    parser.add_argument("--log-every", type=int, default=50)
    parser.add_argument("--batch-size", type=int, default=64, help="windows per rank")
    parser.add_argument(
        "--dataset", type=Path, default=ROOT / "runs" / "datasets" / "ddp-throughput"
    )
    parser.add_argument("--extra", nargs="*", default=[], help="key=value overrides of all runs")
    parser.add_argument("--out", type=Path, default=ROOT / "runs" / "bench_ddp")
    parser.add_argument("--results", type=Path, default=RESULTS)
    args = parser.parse_args(argv)
    if args.ranks < 2:
        parser.error(f"--ranks must be 2 or more, got {args.ranks}")
    payload = {}
    for name, procs, threads in settings(args.ranks):
        row = measure(args.recipe, name, procs, threads, args, args.out / args.recipe)
        payload = merge_row_by(args.results, row, ("recipe", "setting", "extra"))
    title = "Offline training on several processes: DDP ranks against one process"
    print(write_table(args.results, title, payload, table(payload["runs"])))


if __name__ == "__main__":
    main()
