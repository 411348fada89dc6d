"""Latent objective (the TD-MPC paper's Figure 10): the evaluation return of one task trained
with each ``loss.latent_objective`` (consistency, reconstruction, contrastive, none), the same
seeds, everything else the method's.

    python -m benchmarks.latent_objective --env-steps 100000 --seeds 1 2 3 --runs-dir runs/latent_objective
    python -m benchmarks.latent_objective --from-runs --runs-dir runs/latent_objective

Each run is a subprocess of the recipe (``python -m tcwm_rl.recipes.tdmpc``, ``--method``
``tdmpc`` by default, ``num_threads=--num-threads``) in its own folder under ``--runs-dir``
(outside git; the recipe's stdout and stderr go to ``benchmark.log`` there). A folder that
holds a checkpoint is continued with ``resume=true`` (a finished one trains nothing; a larger
``--steps`` / ``--env-steps`` lengthens it), so a stopped benchmark resumes where it was.
``--from-runs`` starts nothing: it summarises the run folders under ``--runs-dir``. Either
way the table (the return at each run's last evaluation, its mean over seeds, agent and env
steps side by side) is printed and written to ``benchmarks/results/latent_objective.json`` and
``.md``, with one figure (``.png``: mean return over seeds against env steps, a line per
objective).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from omegaconf import DictConfig, OmegaConf

from benchmarks.variants import Variants, recipe_command
from tcwm_rl.objectives.tdmpc import LATENT_OBJECTIVES

UNITS = (
    "`agent steps` count decisions, `env steps` physics steps (agent steps x action repeat, "
    "TD-MPC's unit: read the paper's curves there). The return is each run's last evaluation "
    "(its `train.eval_episodes` episodes); the mean is over the seeds listed."
)


def run_command(args: argparse.Namespace, objective: str, seed: int, run_dir: Path) -> list[str]:
    """The recipe's command line of one run (``recipe_command``) with its objective."""
    return recipe_command(args, [f"loss.latent_objective={objective}"], seed, run_dir)


def fields(cfg: DictConfig) -> dict:
    """A run's objective; the method's default, consistency, where its config names none."""
    objective = OmegaConf.select(cfg, "loss.latent_objective", default="consistency")
    return {"objective": str(objective)}


BENCHMARK = Variants(
    name="latent_objective",
    title="Latent objective (TD-MPC's Figure 10)",
    units=UNITS,
    key=("objective",),
    order=LATENT_OBJECTIVES,
    fields=fields,
    run_command=run_command,
    columns=[("latent objective", lambda r: r["objective"])],
    env_steps=100_000,
    figure=True,
)


def main(argv: list[str] | None = None) -> None:
    parser = BENCHMARK.parser(__doc__, env="dmc/cartpole-swingup")
    parser.add_argument(
        "--objectives", nargs="+", default=list(LATENT_OBJECTIVES), choices=LATENT_OBJECTIVES
    )
    args = parser.parse_args(argv)
    BENCHMARK.run(args, args.objectives)


if __name__ == "__main__":
    main()
