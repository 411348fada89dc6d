"""Planning budget (the TD-MPC paper's Figure 6): a trained agent's evaluation return against
the planner's horizon and iterations, next to acting from the policy prior alone.

    python -m benchmarks.planning_budget RUN_DIR --horizons 1 3 5 --iterations 1 2 4 6 --episodes 5

RUN_DIR is a ``tcwm-tdmpc`` run folder (its ``config.yaml`` and checkpoint), of either method.
Every setting evaluates the checkpoint's models on the same evaluation episodes (the eval env
and torch re-seeded before each); the rest of the planner is the run's (its samples, elites,
temperature, momentum, std floor at the checkpoint's step). Nothing of the run changes: no
training, no checkpoint, no log. Rows merge into ``benchmarks/results/planning_budget.json``
(keyed by run and setting), with a Markdown table and one figure (``planning_budget.png``:
return against iterations, a line per horizon, the policy prior dashed).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
from omegaconf import OmegaConf  # noqa: E402
from torchrl.checkpoint import Checkpoint  # noqa: E402

from benchmarks.results_file import merge_row, write_table  # noqa: E402
from tcwm_rl.loops import OnlineLoop, find_checkpoint  # noqa: E402
from tcwm_rl.loops.evaluation import evaluate  # noqa: E402
from tcwm_rl.planners import LatentMPC, PolicyPriorActor  # noqa: E402
from tcwm_rl.recipes import tdmpc  # noqa: E402
from tcwm_rl.recipes.config import build_proposal  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "benchmarks" / "results" / "planning_budget.json"


def load_agent(run_dir: Path) -> tuple[OmegaConf, OnlineLoop, int]:
    """The run's config, its loop with the checkpoint's models loaded, and its agent steps."""
    cfg = OmegaConf.load(run_dir / "config.yaml")
    overrides = {"output_dir": str(run_dir), "eval_only": True, "resume": False}
    cfg = OmegaConf.merge(cfg, {**overrides, "progress": False, "train": {"video_episodes": 0}})
    loop = tdmpc.build(cfg)
    loop.checkpoints.load({"updater"})
    steps = Checkpoint.read_component(find_checkpoint(run_dir), "loop")["agent_steps"]
    return cfg, loop, int(steps)


def make_planner(cfg, loop: OnlineLoop, steps: int, horizon: int | None, iterations: int | None):
    """The run's planner at ``horizon`` and ``iterations`` (None and None: the policy prior)."""
    world_model = loop.updater.loss.world_model
    if horizon is None:
        return PolicyPriorActor(world_model)
    search = {k: v for k, v in cfg.planner.items() if k != "mode"}
    search.update(tdmpc.planner_schedule(cfg).settings(steps))  # the std floor at that step
    search.update(horizon=horizon, iterations=iterations)
    cost = tdmpc.build_cost(cfg, world_model, loop.updater.loss.discount)
    action_dim = loop.env.action_spec.shape[-1]
    return LatentMPC(world_model, cost, action_dim, proposal=build_proposal(cfg), **search)


def evaluate_setting(cfg, loop: OnlineLoop, policy, episodes: int, seed: int) -> dict:
    """``episodes`` evaluation episodes of ``policy`` from the same seeds as every setting."""
    loop.eval_env.set_seed(cfg.seed + 10_000)
    torch.manual_seed(seed)
    start = time.perf_counter()
    result = evaluate(loop.eval_env, policy, episodes, loop.cfg.max_episode_steps)
    seconds = time.perf_counter() - start
    return {
        "mean_return": result.mean_return,
        "std_return": float(np.std(result.returns)),
        "returns": result.returns,
        "ms_per_step": 1000 * seconds / (episodes * loop.cfg.max_episode_steps),
    }


def plot(rows: list[dict], path: Path, title: str) -> None:
    """Return against iterations, one line per horizon; the policy prior as a dashed line."""
    fig, ax = plt.subplots(figsize=(5, 3.5))
    search = [r for r in rows if r["setting"] != "policy"]
    for horizon in sorted({r["horizon"] for r in search}):
        line = sorted(
            (r["iterations"], r["mean_return"]) for r in search if r["horizon"] == horizon
        )
        ax.plot(*zip(*line, strict=True), marker="o", label=f"horizon {horizon}")
    for r in rows:
        if r["setting"] == "policy":
            ax.axhline(r["mean_return"], color="gray", linestyle="--", label="policy prior")
    ax.set_xlabel("planner iterations")
    ax.set_ylabel("evaluation return")
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def table(rows: list[dict]) -> str:
    lines = [
        "| run | env | method | agent steps | env steps | setting | episodes | return | ms / step |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['run']} | {r['env']} | {r['method']} | {r['agent_steps']} | {r['env_steps']} | "
            f"{r['setting']} | {r['episodes']} | {r['mean_return']:.1f} +- {r['std_return']:.1f} "
            f"| {r['ms_per_step']:.0f} |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("run", type=Path, help="a tcwm-tdmpc run folder")
    parser.add_argument("--horizons", type=int, nargs="+", default=[1, 3, 5])
    parser.add_argument("--iterations", type=int, nargs="+", default=[1, 2, 4, 6])
    parser.add_argument("--episodes", type=int, default=5)
    parser.add_argument("--seed", type=int, default=0, help="torch seed of each setting")
    parser.add_argument("--num-threads", type=int, default=1)
    parser.add_argument("--results", type=Path, default=RESULTS)
    args = parser.parse_args(argv)
    if not (args.run / "config.yaml").is_file():
        raise SystemExit(f"planning_budget: {args.run} has no config.yaml; give a run folder.")
    torch.set_num_threads(args.num_threads)
    cfg, loop, steps = load_agent(args.run)
    settings = [(h, i) for h in args.horizons for i in args.iterations] + [(None, None)]
    base = {
        "run": args.run.as_posix(),
        "env": cfg.env,
        "method": tdmpc.method_name(cfg),
        "agent_steps": steps,
        "env_steps": steps * loop.cfg.action_repeat,
        "episodes": args.episodes,
        "threads": args.num_threads,
        "command": " ".join(
            ["python -m benchmarks.planning_budget", args.run.name, "--horizons"]
            + [str(h) for h in args.horizons]
            + ["--iterations", *map(str, args.iterations), "--episodes", str(args.episodes)]
            + ["--num-threads", str(args.num_threads)]
        ),
    }
    payload: dict = {}
    for horizon, iterations in settings:
        name = "policy" if horizon is None else f"h{horizon} i{iterations}"
        policy = make_planner(cfg, loop, steps, horizon, iterations)
        row = {**base, "setting": name, "horizon": horizon, "iterations": iterations}
        row.update(evaluate_setting(cfg, loop, policy, args.episodes, args.seed))
        print(f"{name}: return {row['mean_return']:.1f} ({row['ms_per_step']:.0f} ms / step)")
        payload = merge_row(
            args.results, row, lambda r, n=name: r["run"] == base["run"] and r["setting"] == n
        )
    rows = [r for r in payload["runs"] if r["run"] == base["run"]]
    plot(
        rows, args.results.with_suffix(".png"), f"{cfg.env}, {base['method']}, {steps} agent steps"
    )
    print(write_table(args.results, "Planning budget", payload, table(payload["runs"])))


if __name__ == "__main__":
    main()
