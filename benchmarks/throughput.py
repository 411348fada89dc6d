"""Throughput benchmark: tcwm_rl's TD-MPC2 update and MPPI plan next to torchrl 0.15's own
``TdMpc2Loss`` (driven by ``TdMpc2OptimizationStepper``, what ``TdMpc2Trainer`` runs per
update) and ``TdMpc2Planner``, at TD-MPC2's ``1M`` size and our ``cpu`` size.

    python -m benchmarks.throughput --note "idle machine"
    python -m benchmarks.throughput --quick              # smoke run, writes nothing
    python -m benchmarks.throughput --profile            # short torch.profiler look, writes nothing

Everything runs in ONE process: process-to-process speed varies by ~30% on a shared
machine, so each round times every row once per implementation (which implementation goes
first alternates round by round) and a row's ratio is the ratio of its two medians.
Rows: one model + policy update (batch 256, horizon 3), one plan for a single state
observation, the Q ensemble alone (batch 768 = 256 x 3, the loss's Q call) and the
activations alone (Mish, SimNorm and the Q dropout; with and without autograd). State observation of dim 5 and action
dim 1 (dm_control cartpole), ``--threads`` torch threads (2 by default), ``torch.set_flush_denormal(True)``.

torchrl's side is built from its own Hydra configs (``TdMpc2WorldModelConfig``,
``TdMpc2PolicyPriorConfig``, ``TdMpc2QEnsembleConfig``) and constructors (``TdMpc2Loss``,
``TdMpc2Planner``), with the optimisers ``TdMpc2TrainerConfig``'s factory builds (Adam,
encoder at 0.3 x lr, actor eps 1e-5) and gradient clipping at 20 as ``TdMpc2Trainer``'s
defaults. Results go to ``benchmarks/results/throughput.json`` and ``throughput.md``.
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from types import SimpleNamespace

import tensordict
import torch
import torchrl
from hydra.utils import instantiate
from tensordict import TensorDict
from torch import nn
from torch.nn import functional as F
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import TdMpc2Planner
from torchrl.modules.models.tdmpc2 import SimplicialNormalization
from torchrl.objectives import TdMpc2Loss
from torchrl.trainers.algorithms.configs import (
    TdMpc2PolicyPriorConfig,
    TdMpc2QEnsembleConfig,
    TdMpc2WorldModelConfig,
)
from torchrl.trainers.algorithms.tdmpc2 import TdMpc2OptimizationStepper

from benchmarks.flops import count_gflop
from benchmarks.machine import machine_description
from tcwm_rl.loops import TDMPCUpdater
from tcwm_rl.loops.logging import host_scalars
from tcwm_rl.models import TDMPCModelSize, make_tdmpc_world_model
from tcwm_rl.modules import Mish, SimNorm, SparseDropout
from tcwm_rl.objectives import TDMPCLoss
from tcwm_rl.planners import LatentMPC, RewardValueCost

RESULTS = Path(__file__).resolve().parent / "results"

OBS_DIM, ACTION_DIM = 5, 1  # dm_control cartpole
BATCH, HORIZON = 256, 3
DISCOUNT = 0.99
LR, ENC_LR_SCALE, ACTOR_EPS, GRAD_CLIP, TAU = 3e-4, 0.3, 1e-5, 20.0, 0.01

# TD-MPC2's 1M model and our cpu model (configs/tdmpc/model/{1M,cpu}.yaml). The Q dropout
# is the same on both sides: torchrl's TdMpc2QEnsembleConfig default (0.01) at 1M, off at cpu.
SIZES = {
    "1M": TDMPCModelSize(
        latent_dim=128,
        enc_dim=256,
        mlp_dim=384,
        num_enc_layers=2,
        num_q=2,
        num_bins=101,
        q_dropout=0.01,
    ),
    "cpu": TDMPCModelSize(
        latent_dim=64,
        enc_dim=128,
        mlp_dim=256,
        num_enc_layers=2,
        num_q=2,
        num_bins=101,
        q_dropout=0.0,
    ),
}
PLANNERS = {  # each size's planner settings (num_policy_samples is torchrl's num_pi_trajs)
    "1M": {"num_samples": 512, "num_elites": 64, "iterations": 6, "num_policy_samples": 24},
    "cpu": {"num_samples": 256, "num_elites": 32, "iterations": 4, "num_policy_samples": 16},
}
PLAN_COMMON = {"horizon": HORIZON, "temperature": 0.5, "min_std": 0.05, "max_std": 2.0}


# --- the two implementations ----------------------------------------------------------------
def make_batch(seed: int = 0) -> TensorDict:
    g = torch.Generator().manual_seed(seed)
    shape = (BATCH, HORIZON)
    return TensorDict(
        {
            "observation": torch.randn(*shape, OBS_DIM, generator=g),
            "action": torch.rand(*shape, ACTION_DIM, generator=g) * 2 - 1,
            ("next", "observation"): torch.randn(*shape, OBS_DIM, generator=g),
            ("next", "reward"): torch.rand(*shape, 1, generator=g),
            ("next", "terminated"): torch.zeros(*shape, 1, dtype=torch.bool),
        },
        batch_size=list(shape),
    )


@dataclass
class Side:
    """One implementation at one size: ``update()``, ``plan()``, ``q_forward()``, ``q_fwd_bwd()``."""

    update: Callable[[], dict[str, float]]
    plan: Callable[[], torch.Tensor]
    q_forward: Callable[[], torch.Tensor]
    q_fwd_bwd: Callable[[], None]
    info: dict = field(default_factory=dict)


def build_ours(size: TDMPCModelSize, planner_cfg: dict, batch: TensorDict) -> Side:
    wm = make_tdmpc_world_model("observation", [OBS_DIM], ACTION_DIM, size)
    updater = TDMPCUpdater(
        TDMPCLoss(wm, discount=DISCOUNT),
        lr=LR,
        enc_lr_scale=ENC_LR_SCALE,
        grad_clip=GRAD_CLIP,
        tau=TAU,
    )
    planner = LatentMPC(
        wm, RewardValueCost(wm, DISCOUNT), action_dim=ACTION_DIM, **PLAN_COMMON, **planner_cfg
    )
    obs = torch.randn(OBS_DIM, generator=torch.Generator().manual_seed(1))
    qnet = wm.value.module
    latent, action = q_inputs(size.latent_dim)

    def plan() -> torch.Tensor:
        # Both planners switch their modules to eval mode while planning (no Q dropout).
        return planner(TensorDict({"observation": obs}, [])).get("action")

    def q_forward() -> torch.Tensor:
        qnet.train()
        with torch.no_grad():
            return qnet(latent, action)

    def q_fwd_bwd() -> None:
        qnet.train()
        qnet.zero_grad(set_to_none=True)
        qnet(latent, action).sum().backward()

    return Side(
        update=lambda: host_scalars(updater.step(batch)),  # read as torchrl's side is
        plan=plan,
        q_forward=q_forward,
        q_fwd_bwd=q_fwd_bwd,
        info={"candidates_per_iteration": planner_cfg["num_samples"]},
    )


@dataclass
class TorchrlTdMpc2:
    """torchrl 0.15's TD-MPC2 at one size: its modules, loss, optimisation stepper (with the
    optimisers its trainer factory builds) and planner."""

    world_model: nn.Module
    policy_prior: nn.Module
    q_ensemble: nn.Module
    loss: TdMpc2Loss
    stepper: TdMpc2OptimizationStepper
    planner: TdMpc2Planner


def make_torchrl_tdmpc2(
    size: TDMPCModelSize,
    planner_cfg: dict,
    obs_dim: int = OBS_DIM,
    action_dim: int = ACTION_DIM,
    discount: float = DISCOUNT,
) -> TorchrlTdMpc2:
    """torchrl's TD-MPC2 from its own Hydra configs and constructors (see the module doc)."""
    world_model = instantiate(
        TdMpc2WorldModelConfig(
            observation_dim=obs_dim,
            action_dim=action_dim,
            latent_dim=size.latent_dim,
            encoder_dim=size.enc_dim,
            encoder_depth=max(size.num_enc_layers - 1, 1),
            mlp_dim=size.mlp_dim,
            simnorm_dim=size.simnorm_group,
            num_bins=size.num_bins,
        )
    )
    policy_prior = instantiate(
        TdMpc2PolicyPriorConfig(
            latent_dim=size.latent_dim,
            action_dim=action_dim,
            mlp_dim=size.mlp_dim,
            log_std_min=size.log_std_min,
            log_std_max=size.log_std_max,
        )
    )
    q_ensemble = instantiate(
        TdMpc2QEnsembleConfig(
            latent_dim=size.latent_dim,
            action_dim=action_dim,
            mlp_dim=size.mlp_dim,
            num_q=size.num_q,
            num_bins=size.num_bins,
            vmin=size.vmin,
            vmax=size.vmax,
            dropout=size.q_dropout,
        )
    )
    loss = TdMpc2Loss(
        world_model,
        policy_prior,
        q_ensemble,
        horizon=HORIZON,
        discount=discount,
        observation_key="observation",
        action_key="action",
        reward_key="reward",
        terminated_key="terminated",
    )
    # The optimisers of torchrl.trainers.algorithms.configs.trainers._make_tdmpc2_trainer.
    encoder_params = list(world_model.encoder.parameters())
    other_params = [
        *world_model.dynamics.parameters(),
        *world_model.reward_head.parameters(),
        *q_ensemble.q_params.parameters(),
    ]
    optimizer_model = torch.optim.Adam(
        [{"params": encoder_params, "lr": LR * ENC_LR_SCALE}, {"params": other_params, "lr": LR}],
        lr=LR,
        weight_decay=0.0,
    )
    optimizer_actor = torch.optim.Adam(
        policy_prior.parameters(), lr=LR, eps=ACTOR_EPS, weight_decay=0.0
    )
    stepper = TdMpc2OptimizationStepper(loss, optimizer_model, optimizer_actor, target_tau=TAU)
    planner = TdMpc2Planner(
        world_model,
        policy_prior,
        q_ensemble,
        discount=discount,
        num_pi_trajs=planner_cfg["num_policy_samples"],
        **{k: v for k, v in planner_cfg.items() if k != "num_policy_samples"},
        **PLAN_COMMON,
    )
    return TorchrlTdMpc2(world_model, policy_prior, q_ensemble, loss, stepper, planner)


def build_torchrl(size: TDMPCModelSize, planner_cfg: dict, batch: TensorDict) -> Side:
    theirs = make_torchrl_tdmpc2(size, planner_cfg)
    q_ensemble, stepper, planner = theirs.q_ensemble, theirs.stepper, theirs.planner
    # TdMpc2OptimizationStepper.step reads these attributes of the trainer (its defaults:
    # clip_grad_norm=True, clip_norm=20.0, local learner).
    trainer = SimpleNamespace(
        loss_module=theirs.loss,
        clip_grad_norm=True,
        clip_norm=GRAD_CLIP,
        process_group=None,
        target_net_updater=None,
    )
    obs = torch.randn(OBS_DIM, generator=torch.Generator().manual_seed(1))
    latent, action = q_inputs(size.latent_dim)

    def update() -> dict[str, float]:
        out = stepper.step(trainer, batch)
        return {k: float(v) for k, v in out.items()}

    def plan() -> torch.Tensor:
        # Only what the planner reads: the observation (no is_init, no previous mean).
        return planner(TensorDict({"observation": obs}, [])).get("action")

    def q_td() -> TensorDict:
        return TensorDict({"latent": latent, "action": action}, [latent.shape[0]])

    def q_forward() -> torch.Tensor:
        q_ensemble.train()
        with torch.no_grad():
            return q_ensemble(q_td()).get("q_logits")

    def q_fwd_bwd() -> None:
        q_ensemble.train()
        q_ensemble.zero_grad(set_to_none=True)
        q_ensemble(q_td()).get("q_logits").sum().backward()

    return Side(
        update=update,
        plan=plan,
        q_forward=q_forward,
        q_fwd_bwd=q_fwd_bwd,
        # TdMpc2Planner's num_samples includes the policy trajectories (as TD-MPC2 does).
        info={"candidates_per_iteration": planner_cfg["num_samples"]},
    )


def q_inputs(latent_dim: int) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(2)
    n = BATCH * HORIZON
    latent = torch.softmax(torch.randn(n, latent_dim // 8, 8, generator=g), -1).reshape(n, -1)
    return latent, torch.rand(n, ACTION_DIM, generator=g) * 2 - 1


# --- rows -------------------------------------------------------------------------------------
@dataclass
class Row:
    what: str
    size: str
    ours: Callable[[], object]
    torchrl: Callable[[], object]
    inner: int = 1  # calls per timed sample (for sub-millisecond rows)
    gflop: tuple[float, float] | None = None  # one call's work, ours / torchrl (count_work)
    ours_times: list[float] = field(default_factory=list)
    torchrl_times: list[float] = field(default_factory=list)


def kernel_rows(inner: int) -> list[Row]:
    """The activations the update and plan run most, ours next to torchrl's, with autograd
    (forward + backward, the update's case) and without (the plan's): Mish at [768, 256],
    SimNorm (groups of 8) at [768, 128] and the Q ensemble's 1% dropout at [2, 768, 384]."""
    g = torch.Generator().manual_seed(3)
    kernels = [  # name, shape, ours, torchrl's
        ("Mish", (768, 256), Mish(), F.mish),  # torchrl's MLPs use nn.Mish = F.mish
        ("SimNorm", (768, 128), SimNorm(8), SimplicialNormalization(8)),
        ("Dropout(0.01)", (2, 768, 384), SparseDropout(0.01), torch.nn.Dropout(0.01)),
    ]

    def fwd_bwd(fn: Callable[[torch.Tensor], torch.Tensor], x: torch.Tensor) -> None:
        x.grad = None
        fn(x).sum().backward()

    @torch.no_grad()
    def fwd(fn: Callable[[torch.Tensor], torch.Tensor], x: torch.Tensor) -> None:
        fn(x)

    rows = []
    for name, shape, ours, theirs in kernels:
        x_ours = torch.randn(*shape, generator=g).requires_grad_()
        x_torch = x_ours.detach().clone().requires_grad_()
        dims = ", ".join(map(str, shape))
        modes = [("fwd+bwd", fwd_bwd), ("forward, no grad", fwd)]
        if name.startswith("Dropout"):  # dropout is off while planning
            modes = modes[:1]
        rows += [
            Row(
                f"{name} {mode} [{dims}]",
                "-",
                ours=lambda run=run, ours=ours, x=x_ours: run(ours, x),
                torchrl=lambda run=run, theirs=theirs, x=x_torch: run(theirs, x),
                inner=inner,
            )
            for mode, run in modes
        ]
    return rows


def build_rows(sizes: list[str], quick: bool) -> tuple[list[Row], dict]:
    rows, info = [], {}
    batch = make_batch()
    for name in sizes:
        torch.manual_seed(0)
        ours = build_ours(SIZES[name], PLANNERS[name], batch)
        torch.manual_seed(0)
        theirs = build_torchrl(SIZES[name], PLANNERS[name], batch)
        info[name] = {
            "q_dropout": SIZES[name].q_dropout,
            "planner": {**PLAN_COMMON, **PLANNERS[name]},
            "candidates_per_iteration": {
                "ours": ours.info["candidates_per_iteration"],
                "torchrl": theirs.info["candidates_per_iteration"],
            },
        }
        q_inner = 2 if quick else 5
        rows += [
            Row(
                f"update (model + policy, B={BATCH}, T={HORIZON})", name, ours.update, theirs.update
            ),
            Row("plan (1 obs)", name, ours.plan, theirs.plan),
            Row(
                f"Q ensemble forward, no grad (B={BATCH * HORIZON})",
                name,
                ours.q_forward,
                theirs.q_forward,
                inner=q_inner,
            ),
            Row(
                f"Q ensemble forward + backward (B={BATCH * HORIZON})",
                name,
                ours.q_fwd_bwd,
                theirs.q_fwd_bwd,
                inner=q_inner,
            ),
        ]
    rows.extend(kernel_rows(5 if quick else 20))
    return rows, info


# --- checks, timing, reporting ------------------------------------------------------------------
def sanity_check(rows: list[Row]) -> dict:
    """Both planners give an action of shape [ACTION_DIM] in [-1, 1]; both updates give
    finite losses. Raises on failure; returns what it saw."""
    seen = {}
    for row in rows:
        if row.what.startswith("update"):
            for side, fn in (("ours", row.ours), ("torchrl", row.torchrl)):
                metrics = fn()
                losses = {k: v for k, v in metrics.items() if k.startswith("loss")}
                if not losses or not all(math.isfinite(v) for v in losses.values()):
                    raise RuntimeError(f"{side} update at {row.size}: non-finite losses {losses}")
                seen[f"update/{row.size}/{side}"] = {k: round(v, 5) for k, v in losses.items()}
        elif row.what.startswith("plan"):
            for side, fn in (("ours", row.ours), ("torchrl", row.torchrl)):
                action = fn()
                ok = (
                    tuple(action.shape) == (ACTION_DIM,)
                    and bool(torch.isfinite(action).all())
                    and bool((action.abs() <= 1).all())
                )
                if not ok:
                    raise RuntimeError(f"{side} plan at {row.size}: bad action {action}")
                seen[f"plan/{row.size}/{side}"] = [round(float(a), 4) for a in action]
    return seen


def time_call(fn: Callable[[], object], inner: int) -> float:
    start = time.perf_counter()
    for _ in range(inner):
        fn()
    return (time.perf_counter() - start) / inner


def count_work(rows: list[Row]) -> None:
    """Each update / plan / Q-ensemble row's floating-point work per call, on both sides."""
    for row in rows:
        if row.size != "-":
            row.gflop = (count_gflop(row.ours), count_gflop(row.torchrl))


def measure(rows: list[Row], rounds: int, warmup: int) -> None:
    for r in range(warmup + rounds):
        for row in rows:
            order = [("ours", row.ours), ("torchrl", row.torchrl)]
            if r % 2:
                order.reverse()
            for side, fn in order:
                dt = time_call(fn, row.inner)
                if r >= warmup:
                    (row.ours_times if side == "ours" else row.torchrl_times).append(dt)
        if r == warmup - 1 or (r >= warmup and (r - warmup + 1) % 10 == 0):
            done = "warm-up done" if r < warmup else f"round {r - warmup + 1}/{rounds}"
            print(f"[throughput] {done}", file=sys.stderr, flush=True)


def quartiles(xs: list[float]) -> tuple[float, float, float]:
    if len(xs) < 2:
        return xs[0], xs[0], xs[0]
    q = statistics.quantiles(xs, n=4, method="inclusive")
    return q[0], statistics.median(xs), q[2]


def summarise(rows: list[Row]) -> list[dict]:
    out = []
    for row in rows:
        o25, o50, o75 = quartiles(row.ours_times)
        t25, t50, t75 = quartiles(row.torchrl_times)
        paired = [t / o for o, t in zip(row.ours_times, row.torchrl_times, strict=False)]
        out.append(
            {
                "what": row.what,
                "size": row.size,
                "ours_ms": 1e3 * o50,
                "torchrl_ms": 1e3 * t50,
                "speedup": t50 / o50,
                "ours_iqr_ms": [1e3 * o25, 1e3 * o75],
                "torchrl_iqr_ms": [1e3 * t25, 1e3 * t75],
                "median_paired_ratio": statistics.median(paired),
                "gflop_ours_torchrl": row.gflop,
                "calls_per_sample": row.inner,
                "samples": len(row.ours_times),
                "ours_samples_ms": [round(1e3 * t, 3) for t in row.ours_times],
                "torchrl_samples_ms": [round(1e3 * t, 3) for t in row.torchrl_times],
            }
        )
    return out


def markdown(results: list[dict], meta: dict) -> str:
    sizes = meta["sizes"]
    lines = [
        "# Throughput: tcwm_rl vs torchrl 0.15 TD-MPC2",
        "",
        (
            f"Machine: {meta['machine']}; torchrl {meta['torchrl']}, tensordict "
            f"{meta['tensordict']}; {meta['num_threads']} threads, flush_denormal on."
        ),
        "",
        f"Note: {meta['note'] or '(none)'}.",
        "",
        (
            f"Medians over {meta['rounds']} rounds after {meta['warmup']} warm-up rounds in one "
            "process, the two implementations alternating round by round (IQR = 25th-75th "
            f"percentile). Command: `{meta['command']}`"
        ),
        "",
        "| what | size | ours ms | torchrl ms | torchrl/ours (speed-up) | IQR ours / torchrl ms "
        "| GFLOP per call ours / torchrl |",
        "|---|---|---:|---:|---:|---:|---:|",
    ]
    for r in results:
        (o25, o75), (t25, t75) = r["ours_iqr_ms"], r["torchrl_iqr_ms"]
        work = r.get("gflop_ours_torchrl")
        work = f"{work[0]:.3f} / {work[1]:.3f}" if work else "-"
        lines.append(
            f"| {r['what']} | {r['size']} | {r['ours_ms']:.2f} | {r['torchrl_ms']:.2f} | "
            f"{r['speedup']:.2f}x | {o25:.2f}-{o75:.2f} / {t25:.2f}-{t75:.2f} | {work} |"
        )
    planners = "; ".join(
        f"{n}: {s['planner']['num_samples']} samples, {s['planner']['num_elites']} elites, "
        f"{s['planner']['iterations']} iterations, {s['planner']['num_policy_samples']} "
        f"policy samples, Q dropout {s['q_dropout']} on both sides"
        for n, s in sizes.items()
    )
    candidates = "; ".join(
        f"{n}: ours {s['candidates_per_iteration']['ours']}, "
        f"torchrl {s['candidates_per_iteration']['torchrl']}"
        for n, s in sizes.items()
    )
    lines += [
        "",
        (
            f"Settings: state observation dim {OBS_DIM}, action dim {ACTION_DIM}; update batch "
            f"{BATCH} x horizon {HORIZON}; plan horizon {HORIZON}, temperature "
            f"{PLAN_COMMON['temperature']}, std in [{PLAN_COMMON['min_std']}, "
            f"{PLAN_COMMON['max_std']}]; {planners}."
        ),
        "",
        "Notes:",
        "",
        (
            "- GFLOP: the matmuls (and any attention or convolution) of one call by torch's "
            "FLOP formulas (`benchmarks/flops.py`, 2 per multiply-add): where they are equal, "
            "a speed-up is faster work, not less of it."
        ),
        (
            "- torchrl's update is `TdMpc2OptimizationStepper.step`, what `TdMpc2Trainer` runs "
            "per update (model loss, backward, clip, Adam step; actor loss on the detached "
            "latents, backward, clip, Adam step; target-Q lerp), with the optimisers "
            "`TdMpc2TrainerConfig`'s factory builds (non-fused Adam). Ours is "
            "`TDMPCUpdater.step` (as TD-MPC2's `_update`: the model loss, backward, clip, "
            "Adam step, then the policy loss against the updated Q-nets, backward, clip, Adam "
            "step; fused Adam; `SoftUpdate`)."
        ),
        (
            f"- Candidates per planning iteration (policy trajectories included, as in "
            f"TD-MPC2): {candidates}."
        ),
        (
            "- Both planners switch their modules to eval mode while planning, so the Q dropout "
            "is off in both plans."
        ),
        (
            "- Both sides' encoder and dynamics MLPs end Linear -> LayerNorm -> SimNorm (as "
            "TD-MPC2's)."
        ),
        (
            "- Q ensemble rows: ours `QEnsemble(latent, action)` (stacked weights, one `baddbmm` "
            "per layer); torchrl `TdMpc2QEnsemble(td)` (`vmap` over functional calls); both in "
            "train mode."
        ),
        (
            "- Mish rows: `tcwm_rl.modules.Mish` vs `torch.nn.functional.mish` (torchrl's MLPs "
            "use `nn.Mish`); without autograd ours takes its in-place path."
            "\n- SimNorm rows: `tcwm_rl.modules.SimNorm` (a grouped softmax with a hand-written "
            "backward) vs torchrl's `SimplicialNormalization` (`F.softmax` over groups of 8)."
            "\n- Dropout rows: `tcwm_rl.modules.SparseDropout` (dropped positions drawn as "
            "geometric gaps) vs `nn.Dropout`, both p = 0.01 in train mode, forward + backward."
        ),
        "",
    ]
    return "\n".join(lines)


def profile(rows: list[Row], steps: int = 5) -> None:
    from torch.profiler import ProfilerActivity
    from torch.profiler import profile as torch_profile

    for row in rows:
        if not (row.what.startswith("update") or row.what.startswith("plan")):
            continue
        for side, fn in (("ours", row.ours), ("torchrl", row.torchrl)):
            for _ in range(2):
                fn()
            with torch_profile(activities=[ProfilerActivity.CPU]) as prof:
                for _ in range(steps):
                    fn()
            print(f"\n=== {row.what} / {row.size} / {side} ({steps} calls) ===")
            print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=12))


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--rounds", type=int, default=30, help="timed rounds (default 30)")
    parser.add_argument("--warmup", type=int, default=5, help="warm-up rounds (default 5)")
    parser.add_argument("--sizes", nargs="+", default=list(SIZES), choices=list(SIZES))
    parser.add_argument(
        "--quick",
        action="store_true",
        help="smoke run: 2 rounds after 1 warm-up; writes no results",
    )
    parser.add_argument(
        "--profile",
        action="store_true",
        help="print a torch.profiler table per update/plan row; writes no results",
    )
    parser.add_argument(
        "--note", default="", help="what else ran on the machine (stored in the results)"
    )
    parser.add_argument("--no-write", action="store_true", help="print only")
    parser.add_argument(
        "--threads",
        type=int,
        default=2,
        help="torch CPU threads (default 2; 1 when another job holds a core: two threads "
        "then wait on each other)",
    )
    args = parser.parse_args(argv)
    if args.quick:
        args.rounds, args.warmup = 2, 1

    torch.set_num_threads(args.threads)
    torch.set_flush_denormal(True)
    rows, sizes_info = build_rows(args.sizes, args.quick)
    with set_exploration_type(ExplorationType.RANDOM):  # collection mode for both planners
        checks = sanity_check(rows)
        if args.profile:
            profile(rows)
            return
        count_work(rows)
        measure(rows, args.rounds, args.warmup)
    results = summarise(rows)
    meta = {
        "machine": machine_description(),
        "torchrl": torchrl.__version__,
        "tensordict": tensordict.__version__,
        "num_threads": torch.get_num_threads(),
        "rounds": args.rounds,
        "warmup": args.warmup,
        "note": args.note,
        "command": "python -m benchmarks.throughput "
        + " ".join(
            a if " " not in a else json.dumps(a)
            for a in (argv if argv is not None else sys.argv[1:])
        ),
        "sizes": sizes_info,
        "sanity": checks,
        "date": time.strftime("%Y-%m-%d"),
    }
    text = markdown(results, meta)
    print(text)
    if not (args.quick or args.no_write):
        RESULTS.mkdir(parents=True, exist_ok=True)
        (RESULTS / "throughput.json").write_text(
            json.dumps({"meta": meta, "rows": results}, indent=2) + "\n"
        )
        (RESULTS / "throughput.md").write_text(text)
        print(
            "[throughput] wrote benchmarks/results/throughput.json and throughput.md",
            file=sys.stderr,
        )


if __name__ == "__main__":
    main()
