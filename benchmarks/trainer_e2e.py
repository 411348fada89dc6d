"""End to end, what a user feels: env steps per second of a whole TD-MPC2 ``model=1M``
training run on dm_control cartpole-swingup (state), ours (``tcwm-tdmpc``) against torchrl
0.15's ``TdMpc2Trainer`` with the same settings, back to back, each in a fresh process.

    python -m benchmarks.trainer_e2e --steps 2000 --seed-steps 1000

Both sides: the same env (``make_env``, action repeat 2), ``--seed-steps`` random agent steps
and as many updates at once when they are in, then one update per agent step (collector
batches of 4 steps), batch 256 x horizon 3, MPPI 512 / 64 / 6 with 24 policy samples, a
checkpoint at the end, then one evaluation episode of the planner and one of random actions
(ours: its random baseline and final evaluation; torchrl's trainer evaluates nothing itself,
so the script rolls the two episodes out after ``train()``). torchrl's side is
``throughput.make_torchrl_tdmpc2`` (its own Hydra configs, loss, stepper, planner) driven by
``TdMpc2Trainer`` with a ``SliceSampler`` buffer, as its docs wire it. Rates are agent steps x
action repeat over the wall time of the process (start-up included, the same on both). Run it
with nothing else on the cores. Rows merge into ``benchmarks/results/trainer_e2e.json``, with
a Markdown table.
"""

from __future__ import annotations

import argparse
import shutil
import sys
from pathlib import Path

import torch
from tensordict import TensorDict
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, SliceSampler, TensorDictReplayBuffer
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.trainers.algorithms.tdmpc2 import TdMpc2Trainer

from benchmarks.goal_success import run_subprocess
from benchmarks.results_file import merge_row_by, write_table
from benchmarks.throughput import HORIZON, PLANNERS, SIZES, make_torchrl_tdmpc2
from tcwm_rl.data import DEFAULT_TRAJ_KEY
from tcwm_rl.envs import get_max_episode_steps, make_env

ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "benchmarks" / "results" / "trainer_e2e.json"
ENV, ACTION_REPEAT, FRAMES_PER_BATCH, BATCH = "dmc/cartpole-swingup", 2, 4, 256


def ours_command(args: argparse.Namespace, out: Path) -> list[str]:
    """``tcwm-tdmpc`` at ``model=1M`` with the compared settings."""
    return [
        sys.executable,
        "-m",
        "tcwm_rl",
        "tdmpc",
        "model=1M",
        f"env={ENV}",
        f"action_repeat={ACTION_REPEAT}",
        f"seed={args.seed}",
        f"steps={args.steps}",
        f"train.seed_steps={args.seed_steps}",
        f"train.pretrain_updates={args.seed_steps}",
        f"train.frames_per_batch={FRAMES_PER_BATCH}",
        f"train.eval_every={args.steps}",
        "train.eval_episodes=1",
        f"train.checkpoint_every={args.steps}",
        "train.video_episodes=0",
        f"num_threads={args.threads}",
        "progress=false",
        f"output_dir={out}",
    ]


def train_torchrl(args: argparse.Namespace, out: Path) -> None:
    """torchrl's ``TdMpc2Trainer`` with the compared settings, then the two evaluation
    episodes (this process is timed from outside)."""
    torch.manual_seed(args.seed)
    torch.set_num_threads(args.threads)
    torch.set_flush_denormal(True)  # as ours: denormal Adam moments slow CPU updates
    env = make_env(ENV, action_repeat=ACTION_REPEAT, seed=args.seed)
    obs_dim, action_dim = env.observation_spec["observation"].shape[-1], env.action_spec.shape[-1]
    theirs = make_torchrl_tdmpc2(SIZES["1M"], PLANNERS["1M"], obs_dim, action_dim)
    collector = Collector(
        env,
        theirs.planner,
        frames_per_batch=FRAMES_PER_BATCH,
        total_frames=args.steps,
        init_random_frames=args.seed_steps,
    )
    sampler = SliceSampler(
        slice_len=HORIZON, traj_key=DEFAULT_TRAJ_KEY, strict_length=True, output_layout="batch_time"
    )
    buffer = TensorDictReplayBuffer(
        storage=LazyTensorStorage(args.steps), sampler=sampler, batch_size=BATCH * HORIZON
    )
    trainer = TdMpc2Trainer(
        collector=collector,
        total_frames=args.steps,
        loss_module=theirs.loss,
        planner=theirs.planner,
        optimization_stepper=theirs.stepper,
        replay_buffer=buffer,
        batch_size=BATCH,
        optim_steps_per_batch=FRAMES_PER_BATCH,  # one update per agent step
        seed_pretrain_steps=args.seed_steps,
        progress_bar=False,
        save_trainer_file=out / "trainer.pt",
        save_trainer_interval=args.steps,
        log_interval=args.steps,
    )
    trainer.train()
    steps = get_max_episode_steps(env)
    eval_env = make_env(ENV, action_repeat=ACTION_REPEAT, seed=args.seed + 10_000)
    with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
        eval_env.rollout(steps, theirs.planner)
    eval_env.rollout(steps)  # random actions
    TensorDict({"steps": args.steps}).memmap(out / "done")


def measure(side: str, args: argparse.Namespace) -> dict:
    out = args.out / side
    shutil.rmtree(out, ignore_errors=True)
    out.mkdir(parents=True)
    if side == "ours":
        command = ours_command(args, out)
    else:
        command = [sys.executable, "-m", "benchmarks.trainer_e2e", "--train-torchrl", str(out)]
        command += ["--steps", str(args.steps), "--seed-steps", str(args.seed_steps)]
        command += ["--seed", str(args.seed), "--threads", str(args.threads)]
    wall, _ = run_subprocess(command)  # its peak is the largest child's so far: not this one's
    return {
        "side": side,
        "env": ENV,
        "model": "1M",
        "steps": args.steps,
        "seed_steps": args.seed_steps,
        "threads": args.threads,
        "env_steps_per_s": round(args.steps * ACTION_REPEAT / wall, 2),
        "wall_s": wall,
        "command": (
            f"python -m benchmarks.trainer_e2e --steps {args.steps} --seed-steps "
            f"{args.seed_steps} --threads {args.threads} --seed {args.seed}"
        ),
    }


def table(rows: list[dict]) -> str:
    lines = [
        "| side | env | model | agent steps (seed) | threads | env steps/s | vs torchrl | wall s |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        key = (r["steps"], r["seed_steps"], r["threads"])
        base = [
            o
            for o in rows
            if o["side"] == "torchrl" and (o["steps"], o["seed_steps"], o["threads"]) == key
        ]
        ratio = f"{r['env_steps_per_s'] / base[0]['env_steps_per_s']:.2f}x" if base else "-"
        lines.append(
            f"| {r['side']} | {r['env']} | {r['model']} | {r['steps']} ({r['seed_steps']}) | "
            f"{r['threads']} | {r['env_steps_per_s']:.2f} | {ratio} | {r['wall_s']:.0f} |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--steps", type=int, default=2000, help="agent steps of each run")
    parser.add_argument("--seed-steps", type=int, default=1000)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--out", type=Path, default=ROOT / "runs" / "bench_trainer_e2e")
    parser.add_argument("--results", type=Path, default=RESULTS)
    parser.add_argument("--train-torchrl", type=Path, help=argparse.SUPPRESS)  # the child
    args = parser.parse_args(argv)
    if args.train_torchrl is not None:
        train_torchrl(args, args.train_torchrl)
        return
    if not 0 < args.seed_steps < args.steps or args.steps % FRAMES_PER_BATCH:
        parser.error(
            f"need 0 < --seed-steps < --steps and --steps a multiple of {FRAMES_PER_BATCH}"
        )
    payload = {}
    for side in ("torchrl", "ours"):
        row = measure(side, args)
        payload = merge_row_by(args.results, row, ("side", "steps", "seed_steps", "threads"))
    title = "End to end: a whole TD-MPC2 1M training run, ours against torchrl's TdMpc2Trainer"
    print(write_table(args.results, title, payload, table(payload["runs"])))


if __name__ == "__main__":
    main()
