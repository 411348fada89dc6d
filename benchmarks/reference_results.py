"""Our runs against the reference implementation's own published per-seed results, in the
reference's unit: TD-MPC (nicklashansen/tdmpc ``results/<task>.csv``, env steps) and TD-MPC2
(nicklashansen/tdmpc2 ``results/tdmpc2/<task>.csv``, agent steps).

    python -m benchmarks.reference_results --method tdmpc --env dmc/cartpole-swingup RUN_S1 RUN_S2

Each RUN is a ``tcwm-tdmpc`` run folder of that method and env; its evaluation row at the
reference's step (100k, in the reference's unit) is read from its checkpoint. The row (each
seed's return, their mean, the reference's seeds and mean, our mean over theirs, and whether
it is within the target band, 10%) merges into ``benchmarks/results/reference_results.json``
and its Markdown twin, keyed by method and env. A run short of the step is reported as such.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
from omegaconf import OmegaConf
from torchrl.checkpoint import Checkpoint

from benchmarks.results_file import merge_row, write_table
from tcwm_rl.loops import find_checkpoint

ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "benchmarks" / "results" / "reference_results.json"
BAND = 0.10  # the issues' target: our mean within 10% of the reference's
# (method, env) -> the reference's unit, step, per-seed returns at that step and their source
REFERENCE: dict[tuple[str, str], dict] = {
    ("tdmpc", "dmc/cartpole-swingup"): {
        "unit": "env_steps",
        "step": 100_000,
        "returns": [855, 864, 868, 852, 855],
        "source": "nicklashansen/tdmpc f4d85ec results/cartpole-swingup.csv (seeds 1-5)",
    },
    ("tdmpc", "dmc/reacher-easy"): {
        "unit": "env_steps",
        "step": 100_000,
        "returns": [979, 976, 951, 800, 760],
        "source": "nicklashansen/tdmpc f4d85ec results/reacher-easy.csv (seeds 1-5)",
    },
    ("tdmpc2", "dmc/cartpole-swingup"): {
        "unit": "agent_steps",
        "step": 100_000,
        "returns": [860.5, 789.8, 867.9],
        "source": "nicklashansen/tdmpc2 e9f5932 results/tdmpc2/cartpole-swingup.csv (seeds 1-3)",
    },
    ("tdmpc2", "dmc/reacher-easy"): {
        "unit": "agent_steps",
        "step": 100_000,
        "returns": [977.9, 972.8, 859.9],
        "source": "nicklashansen/tdmpc2 e9f5932 results/tdmpc2/reacher-easy.csv (seeds 1-3)",
    },
}


def run_return(run_dir: Path, unit: str, step: int) -> dict:
    """The run's seed and its evaluation at ``step`` of ``unit`` (or how far it got)."""
    cfg = OmegaConf.load(run_dir / "config.yaml")
    checkpoint = find_checkpoint(run_dir)
    loop = Checkpoint.read_component(checkpoint, "loop")
    rows = [r for r in loop["evals"] if r[unit] == step]
    # the checkpoint's resolved action repeat (the config may say ``auto``)
    repeat = Checkpoint.manifest(checkpoint)["metadata"]["meta"]["action_repeat"]
    reached = loop["agent_steps"] * (int(repeat) if unit == "env_steps" else 1)
    return {
        "run": run_dir.name,
        "seed": int(cfg.seed),
        "return": rows[-1]["return"] if rows else None,
        "episodes": len(rows[-1]["returns"]) if rows else None,
        "reached": reached,
    }


def compare(method: str, env: str, run_dirs: list[Path]) -> dict:
    """The comparison row of ``method`` on ``env`` over ``run_dirs``."""
    if (method, env) not in REFERENCE:
        raise SystemExit(
            f"no reference results for method={method} env={env}; known: "
            f"{', '.join(f'{m} {e}' for m, e in REFERENCE)}."
        )
    ref = REFERENCE[(method, env)]
    runs = [run_return(d, ref["unit"], ref["step"]) for d in run_dirs]
    done = [r["return"] for r in runs if r["return"] is not None]
    ours = float(np.mean(done)) if len(done) == len(runs) else None
    theirs = float(np.mean(ref["returns"]))
    return {
        "method": method,
        "env": env,
        **{k: ref[k] for k in ("unit", "step", "source")},
        "runs": runs,
        "mean": ours,
        "reference_returns": ref["returns"],
        "reference_mean": theirs,
        "ratio": None if ours is None else ours / theirs,
        "within_band": None if ours is None else abs(ours / theirs - 1) <= BAND,
    }


def table(rows: list[dict]) -> str:
    lines = [
        "| method | env | at | ours per seed | ours (mean) | reference per seed | reference (mean) | ours / reference | within 10% |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        seeds = ", ".join(
            f"s{x['seed']} {x['return']:.0f}"
            if x["return"] is not None
            else f"s{x['seed']} at {x['reached']} of {r['step']}"
            for x in r["runs"]
        )
        mean = "-" if r["mean"] is None else f"{r['mean']:.1f}"
        ratio = "-" if r["ratio"] is None else f"{r['ratio']:.3f}"
        within = "-" if r["within_band"] is None else ("yes" if r["within_band"] else "no")
        ref = ", ".join(f"{v:g}" for v in r["reference_returns"])
        lines.append(
            f"| {r['method']} | {r['env']} | {r['step'] / 1000:g}k {r['unit'].replace('_', ' ')} | "
            f"{seeds} | {mean} | {ref} | {r['reference_mean']:.1f} | {ratio} | {within} |"
        )
    sources = sorted({r["source"] for r in rows})
    return "\n".join(lines) + "\n\nReference results: " + "; ".join(sources) + "."


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", type=Path, help="run folders, one per seed")
    parser.add_argument("--method", required=True, choices=sorted({m for m, _ in REFERENCE}))
    parser.add_argument("--env", required=True)
    parser.add_argument("--results", type=Path, default=RESULTS)
    args = parser.parse_args(argv)
    row = compare(args.method, args.env, [d.resolve() for d in args.runs])
    payload = merge_row(
        args.results, row, lambda r: (r["method"], r["env"]) == (row["method"], row["env"])
    )
    title = "Our runs against the reference implementations' published results"
    print(write_table(args.results, title, payload, table(payload["runs"])))


if __name__ == "__main__":
    main()
