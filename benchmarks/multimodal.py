"""Multi-modal RL (the TD-MPC paper's state + camera experiment): the evaluation return of one
dm_control task trained with ``obs=state+pixels`` (the state vector and a camera's frames, one
encoder each, summed into one latent) next to the blind ``obs=state``, the same seeds,
everything else the method's.

    python -m benchmarks.multimodal --method tdmpc --env-steps 500000 --seeds 1 2 3 --runs-dir runs/multimodal
    python -m benchmarks.multimodal --from-runs --runs-dir runs/multimodal

The default task is dmc/quadruped-walk, whose state+pixels camera is its ``egocentric`` one
(``--camera`` picks another, a name or an index). Each run is a subprocess of the recipe
(``python -m tcwm_rl.recipes.tdmpc``, ``num_threads=--num-threads``) in its own folder under
``--runs-dir`` (outside git; the recipe's output goes to ``benchmark.log`` there). A folder
that holds a checkpoint is continued with ``resume=true`` (a finished one trains nothing; a
larger ``--steps`` / ``--env-steps`` lengthens it), so a stopped benchmark resumes where it
was. ``--from-runs`` starts nothing: it summarises the run folders under ``--runs-dir``.
Either way the table (the return at each run's last evaluation, its mean over seeds, agent
and env steps side by side, wall time) is printed and written to
``benchmarks/results/multimodal.json`` and ``.md``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from omegaconf import DictConfig

from benchmarks.learning import logged_cost
from benchmarks.variants import Measure, Variants, recipe_command
from tcwm_rl.envs import OBS_TYPES

OBS = ("state+pixels", "state")  # the multi-modal agent, then the blind one
UNITS = (
    "`agent steps` count decisions, `env steps` physics steps (agent steps x action repeat, "
    "TD-MPC's unit: read the paper's curves there). The return is each run's last evaluation "
    "(its `train.eval_episodes` episodes); the mean is over the seeds listed; wall time is "
    "each run's own, summed over its resumed pieces, at that evaluation (1 torch thread)."
)


def run_command(args: argparse.Namespace, obs: str, seed: int, run_dir: Path) -> list[str]:
    """The recipe's command line of one run (``recipe_command``) with its ``obs`` and, where
    it has frames, ``--camera``."""
    camera = [f"camera={args.camera}"] if args.camera is not None and obs != "state" else []
    return recipe_command(args, [f"obs={obs}", *camera], seed, run_dir)


def fields(cfg: DictConfig) -> dict:
    """A run's observation and camera (None: the recipe's default)."""
    return {"obs": str(cfg.obs), "camera": cfg.get("camera")}


def camera_cell(row: dict) -> str:
    """``-`` for the blind agent, ``default`` for the recipe's camera, else its name or index."""
    if row["obs"] == "state":
        return "-"
    return "default" if row["camera"] is None else str(row["camera"])


BENCHMARK = Variants(
    name="multimodal",
    title="Multi-modal RL: state + camera vs state alone",
    units=UNITS,
    key=("obs", "camera"),
    order=OBS,
    fields=fields,
    run_command=run_command,
    columns=[("obs", lambda r: r["obs"]), ("camera", camera_cell)],
    measures=[
        Measure("wall_s", lambda run_dir: logged_cost(run_dir)[0], "wall (min) per seed", 1 / 60)
    ],
)


def camera_arg(value: str) -> int | str:
    """``--camera``: an index when it is a number, else a camera name."""
    return int(value) if value.lstrip("-").isdigit() else value


def main(argv: list[str] | None = None) -> None:
    parser = BENCHMARK.parser(__doc__, env="dmc/quadruped-walk")
    parser.add_argument("--obs", nargs="+", default=list(OBS), choices=OBS_TYPES)
    parser.add_argument(
        "--camera", type=camera_arg, default=None, help="the frames' camera (default: the recipe's)"
    )
    args = parser.parse_args(argv)
    BENCHMARK.run(args, args.obs)


if __name__ == "__main__":
    main()
