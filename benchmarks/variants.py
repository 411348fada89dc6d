"""One tdmpc recipe setting varied over the same seeds (``latent_objective.py``,
``multimodal.py``): each variant x seed is a resumable recipe subprocess in its own run folder;
the folders are summarised, grouped by variant, and written as a table, JSON and a figure.

A script owns its ``Variants``: the variants and their recipe overrides, the run fields that
name a variant, its columns and measures; the run folders, the running, the summary and the
results files are this module's.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from omegaconf import DictConfig, OmegaConf  # noqa: E402

from benchmarks.learning import fmt, random_scalar, read_curve  # noqa: E402
from benchmarks.machine import machine_description  # noqa: E402
from benchmarks.results_file import write_table  # noqa: E402
from tcwm_rl.recipes.tdmpc_settings import method_name  # noqa: E402
from tcwm_rl.utils.checkpoint import list_checkpoints  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
Column = tuple[str, Callable[[dict], str]]  # a table column: its header, its cell of a row


class Measure(NamedTuple):
    """A run's measure beside its return: a field of the run, listed per seed in its row and
    in a last column of the table."""

    field: str  # the run's and the row's key
    read: Callable[[Path], float | None]  # the measure of a run folder
    header: str  # the table column's
    scale: float = 1.0  # the table's unit per the field's (seconds to minutes: 1 / 60)


def run_name(env: str, method: str, variant: str, seed: int) -> str:
    """The run folder's name: ``dmc_cartpole-swingup-tdmpc-none-s1``, ``+`` written ``_``."""
    return f"{env.replace('/', '_')}-{method}-{variant.replace('+', '_')}-s{seed}"


def recipe_command(
    args: argparse.Namespace, overrides: list[str], seed: int, run_dir: Path
) -> list[str]:
    """The recipe's command line of one run: ``args``' method and env, the variant's
    ``overrides``, the seed, the length (``--env-steps``, else ``--steps``, else the
    method's), ``--num-threads`` and ``--extra``; ``resume=true`` when ``run_dir`` holds a
    checkpoint."""
    length = [f"env_steps={args.env_steps}"] if args.env_steps else []
    length = length or ([f"steps={args.steps}"] if args.steps else [])
    cmd = [
        sys.executable,
        "-m",
        "tcwm_rl.recipes.tdmpc",
        f"method={args.method}",
        f"env={args.env}",
        *overrides,
        f"seed={seed}",
        *length,
        f"output_dir={run_dir}",
        f"num_threads={args.num_threads}",
        "progress=false",
        *args.extra,
    ]
    return cmd + ["resume=true"] if list_checkpoints(run_dir) else cmd


def mean_or_none(values: list[float | None]) -> float | None:
    known = [v for v in values if v is not None]
    return float(np.mean(known)) if known else None


def steps_cell(steps: list[int]) -> str:
    """One step count, or ``min-max`` when the seeds' last evaluations differ."""
    low, high = min(steps), max(steps)
    return str(low) if low == high else f"{low}-{high}"


def seed_cell(seeds: list[int], values: list[float | None], scale: float = 1.0) -> str:
    """``s1: 300.0, s2: -``: each seed's value times ``scale``, ``-`` where it has none."""
    return ", ".join(f"s{s}: {fmt(v, scale, '.1f')}" for s, v in zip(seeds, values, strict=True))


def mean_curve(group: list[dict]) -> list[tuple[int, float]]:
    """(env steps, mean return) at the steps every run of ``group`` evaluated."""
    by_run = [{env: value for _, env, value in r["curve"]} for r in group]
    common = sorted(set.intersection(*(set(c) for c in by_run))) if by_run else []
    return [(step, float(np.mean([c[step] for c in by_run]))) for step in common]


@dataclass(frozen=True)
class Variants:
    """One benchmark of variants: what its script owns, and the running and results of it.

    Attributes:
        name: ``[name]`` progress lines; the default ``runs/<name>`` and
            ``benchmarks/results/<name>.json``.
        title: the Markdown file's.
        units: the note above the table.
        key: the run fields that name a variant; a row per (env, method, *key).
        order: the values of ``key[0]`` in table order; any other after them.
        fields: the ``key`` fields of a run, from its saved ``config.yaml``.
        run_command: the recipe's command line of (args, variant, seed, folder), usually
            ``recipe_command`` with the variant's overrides.
        columns: the variant's table columns, after env and method.
        measures: more per-run fields, listed per seed in a row and in the last columns.
        env_steps: a run's length given neither ``--steps`` nor ``--env-steps`` (None: the
            method's).
        figure: a ``.png`` too: mean return over seeds against env steps, a line a row.
    """

    name: str
    title: str
    units: str
    key: tuple[str, ...]
    order: Sequence[str]
    fields: Callable[[DictConfig], dict]
    run_command: Callable[[argparse.Namespace, str, int, Path], list[str]]
    columns: Sequence[Column]
    measures: Sequence[Measure] = ()
    env_steps: int | None = None
    figure: bool = False

    def parser(self, description: str, env: str) -> argparse.ArgumentParser:
        """The flags every such benchmark takes (``env``: the default task); the script adds
        its variants' flags."""
        parser = argparse.ArgumentParser(
            description=description, formatter_class=argparse.RawDescriptionHelpFormatter
        )
        parser.add_argument("--env", default=env)
        parser.add_argument("--method", default="tdmpc", choices=["tdmpc", "tdmpc2"])
        parser.add_argument("--seeds", nargs="+", type=int, default=[1, 2, 3])
        length = parser.add_mutually_exclusive_group()
        length.add_argument("--steps", type=int, default=None, help="agent steps per run")
        neither = self.env_steps or "the method's"
        length.add_argument(
            "--env-steps", type=int, default=None, help=f"env steps per run (neither: {neither})"
        )
        parser.add_argument("--num-threads", type=int, default=1, help="torch threads per run")
        parser.add_argument("--extra", nargs="*", default=[], help="recipe overrides, key=value")
        parser.add_argument(
            "--runs-dir", type=Path, default=ROOT / "runs" / self.name, help="run folders"
        )
        parser.add_argument(
            "--results", type=Path, default=ROOT / "benchmarks" / "results" / f"{self.name}.json"
        )
        parser.add_argument("--note", default="", help="how the runs were made (machine load, ...)")
        parser.add_argument(
            "--from-runs", action="store_true", help="summarise the run folders; start no run"
        )
        return parser

    def run(self, args: argparse.Namespace, variants: list[str]) -> None:
        """Train every variant x ``--seeds`` (unless ``--from-runs``), rewriting the results
        after each run, then print the table."""
        if not args.from_runs:
            if args.steps is None and args.env_steps is None:
                args.env_steps = self.env_steps
            for seed in args.seeds:  # seed-major: every variant gets each seed before the next
                for variant in variants:
                    self.train(args, variant, seed)
                    self.write_results(args.runs_dir, args.results, args.note)
        print(self.write_results(args.runs_dir, args.results, args.note))

    def train(self, args: argparse.Namespace, variant: str, seed: int) -> None:
        """Start (or continue) one run; its output is appended to ``benchmark.log`` in its
        folder.

        Raises:
            RuntimeError: if the recipe fails, with the end of its log.
        """
        run_dir = args.runs_dir / run_name(args.env, args.method, variant, seed)
        run_dir.mkdir(parents=True, exist_ok=True)
        cmd = self.run_command(args, variant, seed, run_dir)
        log = run_dir / "benchmark.log"
        print(f"[{self.name}] {variant} seed {seed}: {' '.join(cmd[2:])}", flush=True)
        with log.open("a") as f:
            f.write(f"$ {' '.join(cmd)}\n")
            f.flush()
            code = subprocess.run(cmd, stdout=f, stderr=subprocess.STDOUT).returncode
        if code != 0:
            tail = log.read_text()[-3000:]
            raise RuntimeError(f"{' '.join(cmd)} exited with {code}; the end of {log}:\n{tail}")

    def summarize_run(self, run_dir: Path) -> dict | None:
        """One run folder's record from its ``config.yaml`` and evaluation CSVs; None for a
        folder that is not a ``tdmpc`` run."""
        path = run_dir / "config.yaml"
        if not path.is_file():
            return None
        cfg = OmegaConf.load(path)
        repeat = int(cfg.action_repeat)  # the run's saved config holds it resolved
        target = cfg.env_steps // repeat if cfg.get("env_steps") else int(cfg.steps)
        curve = read_curve(run_dir, "return")
        last = curve[-1] if curve else (0, None)
        return {
            "run": run_dir.name,
            "env": str(cfg.env),
            "method": method_name(cfg),
            **self.fields(cfg),
            "seed": int(cfg.seed),
            "action_repeat": repeat,
            "target_agent_steps": target,
            "agent_steps": last[0],
            "env_steps": last[0] * repeat,
            "return": last[1],
            **{m.field: m.read(run_dir) for m in self.measures},
            "random_return": random_scalar(run_dir, "return"),
            "curve": [[step, step * repeat, value] for step, value in curve],
        }

    def group(self, run: dict) -> tuple:
        """The row a run belongs to: (env, method, *key)."""
        return (run["env"], run["method"], *(run[k] for k in self.key))

    def summarize(self, runs: list[dict]) -> list[dict]:
        """One row per (env, method, *key): the runs' last returns, their mean over seeds,
        their steps and measures."""
        groups: dict[tuple, list[dict]] = {}
        for run in runs:
            groups.setdefault(self.group(run), []).append(run)
        rows = []
        for (env, method, *variant), group in groups.items():
            group = sorted(group, key=lambda r: r["seed"])
            rows.append(
                {
                    "env": env,
                    "method": method,
                    **dict(zip(self.key, variant, strict=True)),
                    "seeds": [r["seed"] for r in group],
                    "returns": [r["return"] for r in group],
                    "agent_steps": [r["agent_steps"] for r in group],
                    "env_steps": [r["env_steps"] for r in group],
                    **{m.field: [r[m.field] for r in group] for m in self.measures},
                    "finished": all(r["agent_steps"] >= r["target_agent_steps"] for r in group),
                    "mean_return": mean_or_none([r["return"] for r in group]),
                    "random_return": mean_or_none([r["random_return"] for r in group]),
                }
            )
        order = {value: i for i, value in enumerate(self.order)}
        last = len(order)
        return sorted(rows, key=lambda r: (r["env"], r["method"], order.get(r[self.key[0]], last)))

    def table(self, rows: list[dict]) -> str:
        """The Markdown table of ``rows``: env, method, the variant's columns, seeds, steps,
        returns, random, the measures per seed."""
        headers = [
            "env",
            "method",
            *(header for header, _ in self.columns),
            "seeds",
            "agent steps",
            "env steps",
            "return per seed",
            "mean return",
            "random",
            *(m.header for m in self.measures),
        ]
        lines = [f"| {' | '.join(headers)} |", "|" + "---|" * len(headers)]
        for r in rows:
            stopped = "" if r["finished"] else " (unfinished)"
            cells = [
                r["env"],
                r["method"],
                *(cell(r) for _, cell in self.columns),
                str(len(r["seeds"])),
                steps_cell(r["agent_steps"]) + stopped,
                steps_cell(r["env_steps"]),
                seed_cell(r["seeds"], r["returns"]),
                fmt(r["mean_return"], 1, ".1f"),
                fmt(r["random_return"], 1, ".1f"),
                *(seed_cell(r["seeds"], r[m.field], m.scale) for m in self.measures),
            ]
            lines.append(f"| {' | '.join(cells)} |")
        return "\n".join(lines)

    def plot(self, runs: list[dict], rows: list[dict], path: Path) -> None:
        """Mean return over seeds against env steps, one line per row (in the table's order),
        labelled by its variant alone when every row has the same env and method."""
        fig, ax = plt.subplots(figsize=(5, 3.5))
        keys = [self.group(r) for r in rows]
        for key in keys:
            line = mean_curve([r for r in runs if self.group(r) == key])
            if line:
                shown = key[2:] if len({k[:2] for k in keys}) == 1 else key
                ax.plot(*zip(*line, strict=True), marker="o", label=" ".join(map(str, shown)))
        ax.set_xlabel("env steps")
        ax.set_ylabel("evaluation return (mean over seeds)")
        ax.set_title(", ".join(sorted({f"{k[0]} ({k[1]})" for k in keys})), fontsize=9)
        if keys:
            ax.legend(fontsize=8)
        fig.tight_layout()
        fig.savefig(path, dpi=120)
        plt.close(fig)

    def write_results(self, runs_dir: Path, results: Path, note: str) -> str:
        """Summarise every run folder under ``runs_dir`` into ``results`` (the JSON
        ``{"machine", "note", "rows", "runs"}``, written atomically, its Markdown twin and,
        with ``figure``, the ``.png``); returns the table."""
        runs = [
            r for d in sorted(runs_dir.glob("*")) if d.is_dir() and (r := self.summarize_run(d))
        ]
        rows = self.summarize(runs)
        payload = {"machine": machine_description(), "note": note, "rows": rows, "runs": runs}
        results.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{results.name}.", dir=results.parent)
        with os.fdopen(fd, "w") as f:
            f.write(json.dumps(payload, indent=1))
        os.replace(tmp, results)
        if self.figure:
            self.plot(runs, rows, results.with_suffix(".png"))
        text = self.table(rows)
        notes = f"{self.units}\n\n{text}" + (f"\n\nNote: {note}" if note else "")
        write_table(results, self.title, payload, notes)
        return text
