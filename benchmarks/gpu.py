"""The GPU path at paper scale: each method's paper configuration (TD-MPC2 ``model=5M``, LeWM
and TC-WM ``model=paper``) built by its recipe's own builders on a little real data (TD-MPC2:
random-action steps of its env; LeWM, TC-WM: a small dataset their collector writes), timed
for a fixed number of updates and plans: updates/s (the loop's update: sample, loss, backward,
optimiser), plans/s, peak device memory, and the machine.

    python -m benchmarks.gpu                              # paper scale, device=auto
    python -m benchmarks.gpu --scale cpu --updates 20 --plans 5
    python -m benchmarks.gpu --methods tcwm --extra-tcwm frozen.weights_path=dinov2_vits14_pretrain.pth

On CUDA the updates between two loss checks (``train.check_every``) and the plans after the
first run again under ``torch.cuda.set_sync_debug_mode("error")``: a host sync in them fails
the row (``host_syncs``: ``none`` or the error). A goal planner's plans there leave out
``is_init``, whose reset flags it reads on the host once, at the plan's start (the device is
idle there: the env has just read the last action). On CPU it runs unchanged
(the sync check is CUDA's; ``host_syncs``: ``not checked (cpu)``). TC-WM's paper config needs
DINOv2's weights file (``--extra-tcwm frozen.weights_path=...``); without it that method is
skipped with the reason. Rows merge into ``benchmarks/results/gpu.json`` (keyed by method,
scale and device), with a Markdown table.
"""

from __future__ import annotations

import argparse
import contextlib
import resource
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.collectors import Collector

from benchmarks.results_file import merge_row_by, write_table
from tcwm_rl.data import cache_embeddings, make_replay_buffer, make_window_buffer
from tcwm_rl.envs import get_max_episode_steps, make_env
from tcwm_rl.objectives import TCWMLoss
from tcwm_rl.recipes import lewm, tcwm, tdmpc
from tcwm_rl.recipes.config import compose_config, resolve_device
from tcwm_rl.recipes.goal import (
    action_normalizer,
    block_dim,
    build_frozen_encoder,
    build_goal_planner,
    build_world_model,
    dataset_dir,
    make_offline_loop,
    offline_loop_config,
    prepare_dataset,
    rows_on_device,
)
from tcwm_rl.recipes.tdmpc_settings import resolve_action_repeat

ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "benchmarks" / "results" / "gpu.json"
METHODS = ("tdmpc2", "lewm", "tcwm")
MODELS = {"paper": {"tdmpc2": "5M", "lewm": "paper", "tcwm": "paper"}}
MODELS["cpu"] = dict.fromkeys(METHODS, "cpu")


@dataclass
class Parts:
    """What one method times: ``update()`` (the loop's), ``step(batch)`` on ``sample()``'s
    batches (the update without sampling, for the sync check), ``check()`` (the loss check
    the loop runs every ``check_every`` updates) and ``plan(first)`` (one plan; ``first``: an
    episode's first step)."""

    update: Callable[[], object]
    sample: Callable[[], TensorDictBase]
    step: Callable[[TensorDictBase], object]
    check: Callable[[], None]
    plan: Callable[[bool], torch.Tensor]
    batch_size: int


def tdmpc2_parts(args: argparse.Namespace, device: torch.device, out: Path) -> Parts:
    """TD-MPC2 on ``--data-steps`` random-action steps of its env."""
    overrides = [f"model={MODELS[args.scale]['tdmpc2']}", *args.extra_tdmpc2]
    cfg = compose_config(tdmpc.CONFIG_DIR, overrides=[*overrides, f"output_dir={out}"])
    env = make_env(cfg.env, action_repeat=resolve_action_repeat(cfg), seed=cfg.seed)
    discount = tdmpc.auto(cfg.loss.discount, tdmpc.tdmpc_discount(get_max_episode_steps(env)))
    collector = Collector(env, None, frames_per_batch=args.data_steps, total_frames=args.data_steps)
    steps = next(iter(collector))
    collector.shutdown()
    obs_shape, action_dim = tdmpc.observation_shapes(cfg, env), env.action_spec.shape[-1]
    updater = tdmpc.build_updater(cfg, obs_shape, action_dim, discount, device)
    horizon = tdmpc.auto(cfg.train.horizon, cfg.planner.horizon)
    buffer = make_replay_buffer(args.data_steps, horizon, cfg.batch_size, storage_device=device)
    buffer.extend(steps.to(device))
    planner = tdmpc.build_planner(cfg, updater.loss.world_model, action_dim, discount)
    observation = steps["observation"][:1].to(device)

    def plan(first: bool) -> torch.Tensor:
        td = TensorDict({"observation": observation}, [1], device=device)
        td.set("is_init", torch.full((1, 1), first, device=device))
        return planner(td).get("action")

    return Parts(
        update=lambda: updater.step(buffer.sample()),
        sample=buffer.sample,
        step=updater.step,
        check=updater.check_losses,
        plan=plan,
        batch_size=cfg.batch_size,
    )


def goal_parts(recipe: str, args: argparse.Namespace, device: torch.device, out: Path) -> Parts:
    """LeWM or TC-WM on a ``--episodes``-episode dataset of its env, collected here."""
    extra = args.extra_lewm if recipe == "lewm" else args.extra_tcwm
    overrides = [
        f"model={MODELS[args.scale][recipe]}",
        f"dataset.path={out / 'data'}",
        f"dataset.episodes={args.episodes}",
        "progress=false",
        *extra,
        f"output_dir={out / 'run'}",
    ]
    cfg = compose_config(recipe, overrides=overrides)
    frozen = build_frozen_encoder(cfg) if recipe == "tcwm" else None  # its weights file first
    dataset = prepare_dataset(cfg)
    if frozen is None:
        world_model = build_world_model(cfg, dataset).to(device)
        loss = lewm.build_loss(cfg, world_model)
        optimizer = torch.optim.AdamW(loss.parameters(), **cfg.optim)
        normalizer = action_normalizer(cfg, dataset)
        rows = dataset.steps
    else:
        embeddings = cache_embeddings(dataset, frozen, dataset_dir(cfg), progress=False)
        world_model = build_world_model(cfg, dataset, frozen).to(device)
        loss = TCWMLoss(world_model, **cfg.loss)
        optimizer = tcwm.make_optimizer(loss, world_model, cfg.optim)
        normalizer = None
        rows = tcwm.training_rows(dataset, embeddings, dataset.episode_ids())
    rows = rows_on_device(rows, device, cfg.dataset.on_device)
    buffer = make_window_buffer(rows, cfg.model.history + 1, cfg.batch_size, normalizer)
    config = offline_loop_config(cfg, dataset.meta, device=device)
    loop = make_offline_loop(
        cfg, config, loss, optimizer, buffer, out / "run", device, normalizer, dataset.meta
    )
    planner = build_goal_planner(cfg, world_model, block_dim(dataset), normalizer)
    frames = dataset.steps[:2]  # the first step's observation and, as its goal, the next

    def plan(first: bool) -> torch.Tensor:
        td = TensorDict({}, [1], device=device)
        for key in world_model.encoder.in_keys:
            td.set(key, frames[key][:1].to(device))
            td.set(f"goal_{key}", frames[key][1:2].to(device))
        if first:  # later plans leave the reset flags out: read on the host (see above)
            td.set("is_init", torch.ones(1, 1, dtype=torch.bool, device=device))
        return planner(td).get("action")

    return Parts(
        update=loop.update,
        sample=lambda: loop.buffer.sample().to(device),
        step=loop.step,
        check=loop.updater.check_losses,
        plan=plan,
        batch_size=cfg.batch_size,
    )


def build(method: str, args: argparse.Namespace, device: torch.device, out: Path) -> Parts:
    if method == "tdmpc2":
        return tdmpc2_parts(args, device, out)
    return goal_parts(method, args, device, out)


@contextlib.contextmanager
def sync_errors() -> Iterator[None]:
    """On CUDA: every host sync inside raises (``set_sync_debug_mode("error")``)."""
    torch.cuda.set_sync_debug_mode("error")
    try:
        yield
    finally:
        torch.cuda.set_sync_debug_mode("default")


def synchronize(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def rate(fn: Callable[[], object], count: int, device: torch.device) -> float:
    """Calls of ``fn`` per second over ``count`` calls (the device drained at both ends)."""
    synchronize(device)
    start = time.perf_counter()
    for _ in range(count):
        fn()
    synchronize(device)
    return count / (time.perf_counter() - start)


def host_syncs(parts: Parts, args: argparse.Namespace, device: torch.device) -> str:
    """``none`` if the updates between checks and the later plans run under
    ``sync_errors``, else the error; ``not checked (cpu)`` off CUDA."""
    if device.type != "cuda":
        return f"not checked ({device.type})"
    batches = [parts.sample() for _ in range(args.updates)]
    parts.check()  # the updates below are between two checks
    try:
        with sync_errors():
            for batch in batches:
                parts.step(batch)
            for _ in range(args.plans):
                parts.plan(False)
    except RuntimeError as err:
        return f"found: {str(err).splitlines()[0]}"
    return "none"


def measure(method: str, args: argparse.Namespace, device: torch.device) -> dict:
    out = args.out / method
    parts = build(method, args, device, out)
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
    for _ in range(args.warmup):  # lazy state, allocator and kernel choices
        parts.update()
        parts.plan(True)
    parts.check()
    updates = rate(parts.update, args.updates, device)
    parts.check()
    parts.plan(True)
    plans = rate(lambda: parts.plan(False), args.plans, device)
    row = {
        "method": method,
        "scale": args.scale,
        "model": MODELS[args.scale][method],
        "device": str(device),
        "batch_size": parts.batch_size,
        "updates": args.updates,
        "plans": args.plans,
        "updates_per_s": round(updates, 3),
        "plans_per_s": round(plans, 3),
        "host_syncs": host_syncs(parts, args, device),
    }
    if device.type == "cuda":
        row["peak_gpu_mb"] = round(torch.cuda.max_memory_allocated(device) / 2**20, 1)
    row["peak_rss_mb"] = round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1)
    return row


def table(rows: list[dict]) -> str:
    lines = [
        "| method | model | device | batch | updates/s | plans/s | peak GPU MB | peak RSS MB "
        "| host syncs |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['method']} | {r['model']} | {r['device']} | {r['batch_size']} | "
            f"{r['updates_per_s']:.2f} | {r['plans_per_s']:.2f} | {r.get('peak_gpu_mb', '-')} | "
            f"{r['peak_rss_mb']:.0f} | {r['host_syncs']} |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--methods", nargs="+", choices=METHODS, default=list(METHODS))
    parser.add_argument("--scale", choices=tuple(MODELS), default="paper")
    parser.add_argument("--device", default="auto", help="auto | cpu | cuda | cuda:N")
    parser.add_argument("--updates", type=int, default=20)
    parser.add_argument("--plans", type=int, default=5)
    parser.add_argument("--warmup", type=int, default=2, help="untimed updates and plans first")
    parser.add_argument("--episodes", type=int, default=8, help="LeWM / TC-WM dataset episodes")
    parser.add_argument("--data-steps", type=int, default=1000, help="TD-MPC2's env steps")
    for method in METHODS:
        parser.add_argument(f"--extra-{method}", nargs="*", default=[], help=f"{method} overrides")
    parser.add_argument("--out", type=Path, default=ROOT / "runs" / "bench_gpu")
    parser.add_argument("--results", type=Path, default=RESULTS)
    args = parser.parse_args(argv)
    if min(args.updates, args.plans) < 1:
        parser.error("--updates and --plans must be >= 1")
    device = resolve_device(args.device)
    payload = None
    for method in args.methods:
        try:
            row = measure(method, args, device)
        except FileNotFoundError as err:  # TC-WM paper without DINOv2's weights file
            sys.stderr.write(f"gpu: {method} skipped: {err}\n")
            continue
        row["command"] = "python -m benchmarks.gpu " + " ".join(
            [f"--methods {method}", f"--scale {args.scale}", f"--updates {args.updates}"]
            + [f"--plans {args.plans}"]
        )
        payload = merge_row_by(args.results, row, ("method", "scale", "device"))
    if payload is None:
        raise SystemExit("gpu: no method measured")
    title = "The GPU path: each method's updates and plans"
    print(write_table(args.results, title, payload, table(payload["runs"])))


if __name__ == "__main__":
    main()
