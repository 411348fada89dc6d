"""LeWM planning speed: one CEM plan at LeWM's released configuration (300 samples, top 30,
30 iterations, horizon 5 model steps, action blocks of 5 x 2-D actions, history 3, latent
192, 6-layer AdaLN-zero predictor with 16 heads x 64 and MLP 2048, then the 2048-wide MLP
head ``pred_proj``), ours (``LatentMPC`` + ``GoalLatentCost``: fp32, fp32 with the candidates
split over the threads (``rollout_threads``, with ``--threads`` > 1) and bf16 autocast; its
rollout is the predictor's cached ``rollout_window``) next to the reference implementation's model
(stable-worldmodel's ``LeWM.get_cost``, called once per CEM iteration as its ``CEMSolver``
does), plus one plan at our CPU scale (the TwoRoom and PushT settings of configs/lewm) and
one training step at paper scale (JEPALoss + AdamW, ViT-tiny at 224 px, batch 16 windows of
4 frames, fp32; the reference's published anchor on this CPU is ~4.9 s, shared/FACTS).

    pip install --no-deps stable-worldmodel==0.1.1 einops   # the reference, without its deps
    python -m benchmarks.lewm_planning --note "idle machine"
    python -m benchmarks.lewm_planning --quick               # smoke run, writes nothing

Everything runs in one process; each round times every row once, alternating which side
goes first, and a ratio is the ratio of two medians. Each paper-scale plan's floating-point
work is counted once (``flops.count_gflop``: matmuls and attention), so the table
shows how much of a speed-up is less work and how much is faster work. The reference's modules are loaded
from its files (``wm/lewm/module.py`` and ``lewm.py`` need only torch and einops), its
encoder is skipped (it runs once per plan and is negligible; both sides start from a given
embedding). Results: ``benchmarks/results/lewm_planning.{json,md}``.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import shlex
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path
from types import ModuleType

import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn
from torch.nn import functional as F

from benchmarks.flops import count_gflop
from benchmarks.machine import machine_description
from tcwm_rl.models import (
    LatentWorldModel,
    LeWMModelSize,
    make_lewm_world_model,
    make_window_predictor,
)
from tcwm_rl.objectives import JEPALoss
from tcwm_rl.planners import GoalLatentCost, LatentMPC
from tcwm_rl.recipes.config import compose_config
from tcwm_rl.recipes.goal import lewm_model_size

RESULTS = Path(__file__).resolve().parent / "results"
LATENT, BLOCK, HISTORY = 192, 10, 3
PAPER_CEM = {"num_samples": 300, "num_elites": 30, "iterations": 30, "horizon": 5}
CPU_SETTINGS = {  # env -> what its CPU setting plans with
    "tworoom": "64 px conv, 2-block predictor, CEM 200/20/8",
    "pusht": "64 px conv, 4-block 128-wide predictor, CEM 200/20/8",
}


def load_reference() -> tuple[ModuleType, ModuleType]:
    """stable-worldmodel's LeWM ``module.py`` and ``lewm.py``, loaded from their files."""
    spec = importlib.util.find_spec("stable_worldmodel")
    if spec is None or not spec.submodule_search_locations:
        sys.exit(
            "the reference is not installed: pip install --no-deps stable-worldmodel==0.1.1 einops"
        )
    root = Path(next(iter(spec.submodule_search_locations))) / "wm" / "lewm"
    modules = []
    for name in ("module", "lewm"):
        file_spec = importlib.util.spec_from_file_location(
            f"reference_lewm_{name}", root / f"{name}.py"
        )
        module = importlib.util.module_from_spec(file_spec)
        file_spec.loader.exec_module(module)
        modules.append(module)
    return modules[0], modules[1]


def reference_plan(iterations: int, samples: int, elites: int, horizon: int) -> Callable[[], None]:
    """The reference model at the released sizes; one call = one CEM plan for one env."""
    module, lewm = load_reference()
    predictor = module.Predictor(
        num_frames=HISTORY,
        depth=6,
        heads=16,
        mlp_dim=2048,
        input_dim=LATENT,
        hidden_dim=LATENT,
        output_dim=LATENT,
        dim_head=64,
    )
    model = lewm.LeWM(
        encoder=None,
        predictor=predictor,
        action_encoder=module.Embedder(input_dim=BLOCK, emb_dim=LATENT),
        pred_proj=module.MLP(LATENT, 2048, LATENT, norm_fn=nn.BatchNorm1d),
    ).eval()
    emb, goal = torch.randn(1, 1, LATENT), torch.randn(1, 1, LATENT)

    @torch.inference_mode()
    def plan() -> None:
        mean = torch.zeros(1, horizon, BLOCK)
        std = torch.ones(1, horizon, BLOCK)
        for _ in range(iterations):
            candidates = mean[:, None] + std[:, None] * torch.randn(1, samples, horizon, BLOCK)
            info = {
                "pixels": torch.zeros(1, samples, 1, 1),
                "goal": torch.zeros(1, samples, 1, 1),
                "emb": emb[:, None].expand(1, samples, 1, LATENT),
                "goal_emb": goal[:, None].expand(1, samples, 1, LATENT),
            }
            cost = model.get_cost(info, candidates)
            elite = candidates[0, cost[0].topk(elites, largest=False).indices]
            mean, std = elite.mean(0, keepdim=True), elite.std(0, keepdim=True)

    return plan


def paper_size() -> LeWMModelSize:
    """``model=paper``'s sizes and layout (configs/lewm/model/paper.yaml)."""
    return lewm_model_size(compose_config("lewm", overrides=["model=paper"]))


def our_paper_model() -> LatentWorldModel:
    """``model=paper``'s predictor (LeWM's layout) behind an identity encoder."""
    predictor = make_window_predictor(BLOCK, paper_size())
    return LatentWorldModel(
        encoder=TensorDictModule(nn.Identity(), in_keys=["pixels"], out_keys=["latent"]),
        dynamics=TensorDictModule(predictor, in_keys=["latent", "action"], out_keys=["next"]),
        history=HISTORY,
    ).eval()


def our_plan(
    world_model: LatentWorldModel,
    obs: torch.Tensor,
    goal: torch.Tensor,
    cem: dict,
    autocast_dtype: str | None = None,
    rollout_threads: int = 1,
    observed: int = 1,
) -> Callable[[], None]:
    """One plan of ``world_model`` from ``observed`` frames of the episode (1: its first)."""
    planner = LatentMPC(
        world_model,
        GoalLatentCost(),
        BLOCK,
        schedule="cem",
        num_policy_samples=0,
        max_std=1.0,
        goal_keys={"pixels": "goal_pixels"},
        autocast_dtype=autocast_dtype,
        rollout_threads=rollout_threads,
        **cem,
    )
    td = TensorDict(
        {"pixels": obs, "goal_pixels": goal, "is_init": torch.ones(1, 1, dtype=torch.bool)}, [1]
    )
    for _ in range(observed - 1):  # earlier plans of the episode fill the window; from then
        planner(td.clone())  # on each plan sees observed - 1 past frames (the window slides)
        td["is_init"] = torch.zeros(1, 1, dtype=torch.bool)
    return lambda: planner(td.clone())


def paper_train_step(batch: int = 16) -> Callable[[], None]:
    """One JEPALoss + AdamW step of the paper-scale LeWM model (ViT-tiny, 224 px)."""
    loss = JEPALoss(make_lewm_world_model(BLOCK, paper_size()), sigreg_weight=0.09)
    optimizer = torch.optim.AdamW(loss.parameters(), lr=5e-5)
    window = TensorDict(
        {
            "pixels": torch.randint(0, 255, (batch, HISTORY + 1, 3, 224, 224), dtype=torch.uint8),
            "action": torch.rand(batch, HISTORY + 1, BLOCK) * 2 - 1,
        },
        [batch, HISTORY + 1],
    )

    def step() -> None:
        out = loss(window)
        optimizer.zero_grad()
        (out["loss_pred"] + out["loss_sigreg"]).backward()
        optimizer.step()

    return step


def cpu_setting(env: str) -> tuple[LatentWorldModel, dict]:
    """The CPU-scale model and CEM of ``recipes/lewm.py env=<env>`` (configs/lewm, with the
    env's env_model/ file), untrained, in eval mode."""
    cfg = compose_config("lewm", overrides=[f"env={env}"])
    model = make_lewm_world_model(BLOCK, lewm_model_size(cfg)).eval()
    cem = {k: cfg.planner[k] for k in ("num_samples", "num_elites", "iterations", "horizon")}
    return model, cem


PAPER_PLAN_ROWS = (
    "reference (stable-worldmodel), fp32",
    "ours, fp32",
    "ours, fp32, candidates split over the threads (planner.rollout_threads)",
    "ours, bf16 autocast",
)
MID_EPISODE = "ours, fp32, mid-episode plan (2 past frames: history 3)"
# planning per 50-env-step episode (10 blocks of 5): (label, [(row, plans per episode)])
EPISODES = (
    (
        "reference protocol (2 solves of 5 blocks, each from 1 frame), the reference",
        [(PAPER_PLAN_ROWS[0], 2)],
    ),
    ("reference protocol, ours", [(PAPER_PLAN_ROWS[1], 2)]),
    (
        "our earlier cadence at paper scale (a solve every block, history 3), ours",
        [(PAPER_PLAN_ROWS[1], 1), (MID_EPISODE, 9)],
    ),
)


def build_rows(quick: bool, threads: int, bf16: bool = True) -> dict[str, Callable[[], None]]:
    cem = dict(PAPER_CEM, iterations=3) if quick else PAPER_CEM
    paper = our_paper_model()
    emb, goal = torch.randn(1, LATENT), torch.randn(1, LATENT)
    frame = torch.randint(0, 255, (1, 3, 64, 64), dtype=torch.uint8)
    cpu_rows = {}
    for env, label in CPU_SETTINGS.items():
        model, cpu_cem = cpu_setting(env)
        cpu_rows[f"ours, cpu scale, env={env} ({label}), fp32"] = our_plan(
            model, frame, frame.clone(), cpu_cem
        )
    reference, fp32, fp32_split, bf16_row = PAPER_PLAN_ROWS
    split = {fp32_split: our_plan(paper, emb, goal, cem, rollout_threads=threads)}
    return {
        reference: reference_plan(
            cem["iterations"], cem["num_samples"], cem["num_elites"], cem["horizon"]
        ),
        fp32: our_plan(paper, emb, goal, cem),
        MID_EPISODE: our_plan(paper, emb, goal, cem, observed=HISTORY),
        **(split if threads > 1 else {}),
        **({bf16_row: our_plan(paper, emb, goal, cem, "bfloat16")} if bf16 else {}),
        **cpu_rows,
        "ours, training step at paper scale (batch 16 x 4 frames, 224 px), fp32": (
            paper_train_step(2 if quick else 16)
        ),
    }


GEMM_SHAPES = {  # the predictor's matmuls at 300 candidates x 3 window positions: (rows, in, out)
    "qkv": (900, LATENT, 3 * 1024),
    "mlp in": (900, LATENT, 2048),
    "mlp out": (900, 2048, LATENT),
}


def gemm_rates(rounds: int = 15) -> dict[str, float]:
    """Median fp32 GFLOP/s of one ``F.linear`` at each of the predictor's main shapes."""
    rates = {}
    for name, (rows, d_in, d_out) in GEMM_SHAPES.items():
        x, w, b = torch.randn(rows, d_in), torch.randn(d_out, d_in), torch.randn(d_out)
        F.linear(x, w, b)
        times = []
        for _ in range(rounds):
            start = time.perf_counter()
            F.linear(x, w, b)
            times.append(time.perf_counter() - start)
        rates[name] = 2 * rows * d_in * d_out / statistics.median(times) / 1e9
    return rates


def measure(rows: dict[str, Callable[[], None]], rounds: int) -> dict[str, list[float]]:
    times: dict[str, list[float]] = {name: [] for name in rows}
    names = list(rows)
    for name in names:  # warm-up
        rows[name]()
    for r in range(rounds):
        for name in names if r % 2 == 0 else names[::-1]:
            start = time.perf_counter()
            rows[name]()
            times[name].append(time.perf_counter() - start)
        print(f"round {r + 1}/{rounds}", {k: f"{v[-1]:.2f}s" for k, v in times.items()}, flush=True)
    return times


def markdown(payload: dict) -> str:
    ref_row = payload["rows"]["reference (stable-worldmodel), fp32"]
    ref, ref_gflop = ref_row["median_s"], ref_row.get("gflop")
    lines = [
        "# LeWM planning speed: one CEM plan",
        "",
        f"Machine: {payload['machine']}; {payload['threads']} threads.",
        "",
        f"Note: {payload['note']}",
        "",
        f"Medians over {payload['rounds']} rounds in one process, rows alternating order. "
        f"Command: `{payload['command']}`",
        "",
        "| row | median s | min-max s | reference / this (speed-up) | GFLOP per plan "
        "| reference / this GFLOP |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    for name, row in payload["rows"].items():
        ratio = f"{ref / row['median_s']:.2f}x" if name in (*PAPER_PLAN_ROWS, MID_EPISODE) else "-"
        work = (
            f"{row['gflop']:.0f} | {ref_gflop / row['gflop']:.2f}x" if "gflop" in row else "- | -"
        )
        lines.append(
            f"| {name} | {row['median_s']:.2f} | {min(row['times']):.2f}-{max(row['times']):.2f} "
            f"| {ratio} | {work} |"
        )
    lines += [
        "",
        f"Paper-scale rows: {PAPER_CEM['num_samples']} samples, top {PAPER_CEM['num_elites']}, "
        f"{PAPER_CEM['iterations']} iterations, horizon {PAPER_CEM['horizon']} model steps, "
        f"action block {BLOCK}, history {HISTORY}, latent {LATENT}; one env. Both sides start "
        "from a given embedding (the encoder runs once per plan on either side). GFLOP: "
        "matmuls and attention of one plan by torch's FLOP formulas (2 per multiply-add). "
        "The split row plans the same candidates as `ours, fp32` in one chunk per thread, each "
        "on a Python thread with one torch thread (`planner.rollout_threads`); its work is "
        "that row's (the counter cannot see into worker threads).",
    ]
    rows = payload["rows"]
    lines += [
        "",
        "## Planning time per episode (50 env steps = 10 blocks of 5)",
        "",
        "| protocol, side | plans | seconds per episode |",
        "|---|---|---:|",
    ]
    for label, plans in EPISODES:
        if all(row in rows for row, _ in plans):
            total = sum(rows[row]["median_s"] * n for row, n in plans)
            counts = " + ".join(f"{n} x `{row}`" for row, n in plans)
            lines.append(f"| {label} | {counts} | {total:.1f} |")
    lines += [
        "",
        "The reference protocol (`scripts/plan/config/*.yaml`: horizon 5, receding horizon 5, "
        "history 1) executes all 5 planned blocks, so an episode costs 2 solves, each from the "
        "current frame alone; each episode figure is medians of plan rows times the plans.",
    ]
    rates, ours = payload.get("gemm_gflop_per_s"), rows["ours, fp32"]
    if rates and "gflop" in ours:
        best = max(rates.values())
        floor = ours["gflop"] / best
        shapes = ", ".join(f"{k} {v:.0f}" for k, v in rates.items())
        lines += [
            "",
            f"fp32 GEMM rate here at the predictor's shapes (`F.linear`, 900 rows; GFLOP/s): "
            f"{shapes}. At the best of them with nothing else to run, our fp32 plan's "
            f"{ours['gflop']:.0f} GFLOP would take {floor:.1f} s: at most "
            f"{ref / floor:.2f}x the measured reference.",
        ]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--quick", action="store_true", help="3 CEM iterations, 1 round, no files")
    parser.add_argument("--note", default="")
    parser.add_argument(
        "--no-bf16", action="store_true", help="skip the bf16 row (slow on CPUs without bf16 units)"
    )
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    rows = build_rows(args.quick, args.threads, bf16=not args.no_bf16)
    times = measure(rows, 1 if args.quick else args.rounds)
    counted = [
        name
        for name in (*PAPER_PLAN_ROWS, MID_EPISODE)
        if name in rows and name != PAPER_PLAN_ROWS[2]
    ]
    gflop = {name: count_gflop(rows[name]) for name in counted}  # modes do not reach workers
    rates = gemm_rates()
    payload = {
        "machine": machine_description(),
        "threads": args.threads,
        "rounds": len(next(iter(times.values()))),
        "note": args.note,
        "command": shlex.join(["python", "benchmarks/lewm_planning.py", *(argv or sys.argv[1:])]),
        "gemm_gflop_per_s": rates,
        "rows": {
            k: {"median_s": statistics.median(v), "times": v}
            | ({"gflop": gflop[k]} if k in gflop else {})
            for k, v in times.items()
        },
    }
    print(markdown(payload))
    if not args.quick:
        RESULTS.mkdir(parents=True, exist_ok=True)
        (RESULTS / "lewm_planning.json").write_text(json.dumps(payload, indent=1))
        (RESULTS / "lewm_planning.md").write_text(markdown(payload))


if __name__ == "__main__":
    main()
