"""Online TD-MPC on several env processes (``env_workers``): env frames per second of
collection alone at each number of workers, with random actions (the envs' own cost) and with
the planner's (one planner call for the batch of envs, as training collects), and the env
steps per second of a whole short training run (seeding, updates, evaluation, checkpoints;
what a user feels), each training run in a fresh process.

    python -m benchmarks.online_collection --env dmc/cartpole-swingup --workers 1 2

Collection uses a fresh ``model=`` TD-MPC2 from the recipe's own ``build`` (its planner and
env, ``train.frames_per_batch`` frames per worker per batch); its rate is the frames after the
first batch over their wall time, so the workers' start is left out. Env frames count physics
steps (agent steps x action repeat). Run it with nothing else on the cores. Rows merge into
``benchmarks/results/online_collection.json`` (keyed by env, model, what and workers), with a
Markdown table.
"""

from __future__ import annotations

import argparse
import shutil
import sys
import time
from pathlib import Path

import torch
from torchrl.collectors import Collector

from benchmarks.goal_success import run_subprocess
from benchmarks.results_file import merge_row_by, write_table
from tcwm_rl.recipes import tdmpc
from tcwm_rl.recipes.config import compose_config
from tcwm_rl.recipes.tdmpc_settings import resolve_action_repeat

ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "benchmarks" / "results" / "online_collection.json"


def collection_rate(args: argparse.Namespace, workers: int, actions: str, out: Path) -> dict:
    """Env frames per second of ``args.frames`` agent steps collected by ``workers`` envs
    with ``actions`` (``random`` or ``planner``)."""
    overrides = [  # after --extra: the settings measured win
        *args.extra,
        f"env={args.env}",
        f"model={args.model}",
        f"env_workers={workers}",
        f"num_threads={args.threads}",
        "progress=false",
        "train.video_episodes=0",
        f"output_dir={out / f'collect-{workers}'}",
    ]
    loop = tdmpc.build(compose_config(tdmpc.CONFIG_DIR, overrides=overrides))
    batch = loop.cfg.frames_per_batch
    total = max(2, -(-args.frames // batch) + 1) * batch  # the first batch is not timed
    collector = Collector(
        loop.env,
        loop.policy if actions == "planner" else None,
        frames_per_batch=batch,
        total_frames=total,
    )
    try:
        frames, start = 0, None
        for data in collector:
            if start is None:
                start = time.perf_counter()
                continue
            frames += data.numel()
        seconds = time.perf_counter() - start
    finally:
        collector.shutdown()
        loop.eval_env.close()
    repeat = loop.cfg.action_repeat
    return {
        "what": f"collection, {actions} actions",
        "workers": workers,
        "agent_steps": frames,
        "env_frames_per_s": round(frames * repeat / seconds, 1),
        "seconds": round(seconds, 2),
    }


def training_rate(args: argparse.Namespace, workers: int, out: Path) -> dict:
    """Env steps per second of a whole ``args.loop_steps``-step training run."""
    run_dir = out / f"train-{workers}"
    shutil.rmtree(run_dir, ignore_errors=True)
    overrides = [
        *args.extra,
        f"env={args.env}",
        f"model={args.model}",
        f"env_workers={workers}",
        f"num_threads={args.threads}",
        f"steps={args.loop_steps}",
        f"train.seed_steps={args.loop_steps // 2}",
        f"train.pretrain_updates={args.pretrain_updates}",
        f"train.checkpoint_every={args.loop_steps // 2}",
        "train.eval_episodes=1",
        "train.video_episodes=0",
        "progress=false",
        f"output_dir={run_dir}",
    ]
    wall, peak = run_subprocess([sys.executable, "-m", "tcwm_rl", "tdmpc", *overrides])
    cfg = compose_config(tdmpc.CONFIG_DIR, overrides=overrides)
    env_steps = args.loop_steps * resolve_action_repeat(cfg)
    return {
        "what": "whole training run",
        "workers": workers,
        "agent_steps": args.loop_steps,
        "env_frames_per_s": round(env_steps / wall, 1),
        "seconds": wall,
        "peak_rss_mb": peak,
    }


def table(rows: list[dict]) -> str:
    lines = [
        "| env | model | what | env workers | agent steps | env frames/s | vs 1 worker | s |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        one = [
            o
            for o in rows
            if (o["env"], o["model"], o["what"], o["workers"])
            == (r["env"], r["model"], r["what"], 1)
        ]
        ratio = f"{r['env_frames_per_s'] / one[0]['env_frames_per_s']:.2f}x" if one else "-"
        lines.append(
            f"| {r['env']} | {r['model']} | {r['what']} | {r['workers']} | {r['agent_steps']} "
            f"| {r['env_frames_per_s']:.0f} | {ratio} | {r['seconds']:.1f} |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--env", default="dmc/cartpole-swingup")
    parser.add_argument("--model", default="cpu", help="the recipe's model= size")
    parser.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    parser.add_argument(
        "--threads", type=int, default=1, help="the training process's torch threads"
    )
    parser.add_argument("--frames", type=int, default=400, help="agent steps of collection timed")
    parser.add_argument(
        "--loop-steps", type=int, default=2000, help="agent steps of each run; 0: none"
    )
    parser.add_argument("--pretrain-updates", type=int, default=100)
    parser.add_argument("--extra", nargs="*", default=[], help="key=value overrides of all")
    parser.add_argument("--out", type=Path, default=ROOT / "runs" / "bench_online_collection")
    parser.add_argument("--results", type=Path, default=RESULTS)
    args = parser.parse_args(argv)
    if min(args.workers) < 1:
        parser.error(f"--workers must be >= 1, got {args.workers}")
    torch.set_num_threads(args.threads)
    rows = []
    for workers in args.workers:
        for actions in ("random", "planner"):
            rows.append(collection_rate(args, workers, actions, args.out))
        if args.loop_steps > 0:
            rows.append(training_rate(args, workers, args.out))
    words = [f"--env {args.env}", f"--model {args.model}", f"--threads {args.threads}"]
    words += [f"--frames {args.frames}", f"--loop-steps {args.loop_steps}"]
    words += [f"--pretrain-updates {args.pretrain_updates}"]
    words += [f"--extra {' '.join(args.extra)}"] if args.extra else []
    command = " ".join(["python -m benchmarks.online_collection", *words])
    payload = {}
    for row in rows:
        row = {"env": args.env, "model": args.model, "threads": args.threads, **row}
        row["command"] = f"{command} --workers {row['workers']}"
        payload = merge_row_by(args.results, row, ("env", "model", "what", "workers"))
    title = "Online TD-MPC collection on several env processes"
    print(write_table(args.results, title, payload, table(payload["runs"])))


if __name__ == "__main__":
    main()
