"""Evaluate a trained goal-reaching world model (a ``tcwm-lewm`` or ``tcwm-tcwm`` run) with
LeWM's protocol: 50 episodes, each starting at a random state of the dataset (``eval.task_source``:
a held-out episode's, or any row's as LeWM's reference draws them) with the goal 25 env steps
later in the same episode, 50 env steps of budget, success by the env's own criterion; a random
policy on the same tasks alongside. A run trained on z-scored actions plans with the statistics
its checkpoint carries.

    tcwm-evaluate run=runs/lewm/tworoom-cpu-s1
    tcwm-evaluate run=runs/lewm/tworoom-cpu-s1 eval.episodes=100 planner.iterations=16
    tcwm-evaluate run=runs/tcwm/tworoom-cpu-s1

``run=`` is the run's output folder (its config.yaml and checkpoint); any other
``key=value`` overrides that config (eval.*, planner.*). Writes eval.json, summary.png and
videos to ``<run>/evaluate`` (or ``out=DIR``). Hydra's command line works over the run's
config: ``--help`` (with ``run=``) lists its keys, ``--cfg job`` prints it, ``-m eval.seed=0,1``
evaluates once per value, each into its own folder under ``out``.
"""

from __future__ import annotations

import sys
from pathlib import Path

import torch
from hydra._internal.utils import get_args_parser
from hydra.core.hydra_config import HydraConfig
from hydra.errors import OverrideParseException
from omegaconf import DictConfig, OmegaConf
from torchrl.checkpoint import Checkpoint

from tcwm_rl.data import ActionNormalizer, OfflineDataset
from tcwm_rl.loops import find_checkpoint, load_checkpoint
from tcwm_rl.models import LatentWorldModel
from tcwm_rl.recipes.config import (
    ConfigError,
    check_output_folder,
    compose_config,
    resolve_device,
    run_hydra,
    sweep_jobs,
)
from tcwm_rl.recipes.goal import (
    GOAL_RECIPES,
    build_world_model,
    evaluate_planner,
    normalizer_from_meta,
    prepare_dataset,
)
from tcwm_rl.recipes.validation import validate_config


def parse_args(argv: list[str]) -> tuple[Path, Path | None, list[str]]:
    run_dir, out, overrides = None, None, []
    for arg in argv:
        key, sep, value = arg.partition("=")
        if not sep:
            raise ConfigError(f"evaluate: expected key=value arguments, got {arg!r}.")
        if key == "run":
            run_dir = Path(value)
        elif key == "out":
            out = Path(value)
        else:
            overrides.append(arg)
    if run_dir is None:
        raise ConfigError(
            "evaluate: give the run folder to evaluate, e.g. run=runs/lewm/tworoom-cpu-s1."
        )
    return run_dir, out, overrides


def load_run_config(run_dir: Path, overrides: list[str]) -> DictConfig:
    """The run's config.yaml over its recipe's current defaults, then ``overrides``.

    Over the defaults, a folder written before a config key existed still loads, with that
    key's default.

    Args:
        run_dir: the run's output folder (its config.yaml and checkpoint).
        overrides: ``key=value`` overrides of the run's config.

    Returns:
        The run's config.

    Raises:
        ConfigError: if ``run_dir`` holds no config.yaml, its recipe is not a goal recipe, an
            override names an unknown config key, or a value is bad (``validate_config``).
    """
    path = run_dir / "config.yaml"
    if not path.is_file():
        raise ConfigError(
            f"evaluate: {path} does not exist; run= must be a recipe's output folder."
        )
    saved = OmegaConf.load(path)
    if saved.get("recipe") not in GOAL_RECIPES:
        raise ConfigError(
            f"evaluate: {path} has recipe={saved.get('recipe')!r}; expected one of {GOAL_RECIPES}."
        )
    defaults = compose_config(saved.recipe, overrides=[f"model={saved.model.name}"])
    cfg = OmegaConf.merge(OmegaConf.to_container(defaults), saved)
    if "normalize_actions" in cfg.dataset and "normalize_actions" not in saved.get("dataset", {}):
        cfg.dataset.normalize_actions = False  # a run from before the option: raw actions
    for item in overrides:
        key = item.partition("=")[0]
        if OmegaConf.select(cfg, key, default="__missing__") == "__missing__":
            raise ConfigError(f"evaluate: unknown config key {key!r} in override {item!r}.")
    cfg = OmegaConf.merge(cfg, OmegaConf.from_dotlist(overrides))
    validate_config(cfg, cfg.recipe)
    return cfg


def load_world_model(cfg: DictConfig, run_dir: Path, dataset: OfflineDataset) -> LatentWorldModel:
    """The run's world model (``cfg.recipe``) with the weights of its newest checkpoint.

    Args:
        cfg: the run's config.
        run_dir: the run's output folder.
        dataset: the dataset the world model is built for.

    Returns:
        The world model.
    """
    state = load_checkpoint(run_dir, {"env": cfg.env, "model": cfg.model.name})
    world_model = build_world_model(cfg, dataset)
    prefix = "world_model."
    weights = {
        k[len(prefix) :]: v for k, v in state["updater"]["loss"].items() if k.startswith(prefix)
    }
    world_model.load_state_dict(weights)
    return world_model


def load_action_normalizer(cfg: DictConfig, run_dir: Path) -> ActionNormalizer | None:
    """The action statistics the run's newest checkpoint was trained with.

    Args:
        cfg: the run's config; the statistics are checked against
            ``cfg.dataset.normalize_actions``.
        run_dir: the run's output folder.

    Returns:
        The action statistics; None: raw actions.

    Raises:
        ConfigError: if ``cfg.dataset.normalize_actions`` does not match the checkpoint.
    """
    meta = Checkpoint.manifest(find_checkpoint(run_dir))["metadata"]["meta"]
    normalizer = normalizer_from_meta(meta)
    wanted = bool(cfg.dataset.get("normalize_actions", False))
    if wanted != (normalizer is not None):
        trained = "z-scored" if normalizer is not None else "raw"
        raise ConfigError(
            f"evaluate: {run_dir} was trained on {trained} actions (its checkpoint "
            f"{'carries' if normalizer is not None else 'has no'} action statistics), but "
            f"dataset.normalize_actions={wanted}; evaluate with "
            f"dataset.normalize_actions={not wanted}."
        )
    return normalizer


def evaluate(cfg: DictConfig, run_dir: Path, out: Path) -> dict:
    """Run LeWM's protocol for the model of ``run_dir`` under ``cfg``.

    Writes eval.json, summary.png and videos to ``out``, prints one line.

    Args:
        cfg: the run's config, with any overrides.
        run_dir: the run's output folder.
        out: the folder the outputs are written to.

    Returns:
        The evaluation report.
    """
    torch.manual_seed(cfg.seed)
    torch.set_num_threads(cfg.num_threads)
    dataset = prepare_dataset(cfg, collect=False)
    world_model = load_world_model(cfg, run_dir, dataset).to(resolve_device(cfg.device))
    normalizer = load_action_normalizer(cfg, run_dir)
    report = evaluate_planner(cfg, world_model, dataset, out, action_normalizer=normalizer)
    planner, random = report["planner"], report["random"]
    print(
        f"[evaluate] {cfg.env}: success {100 * planner['success_rate']:.0f}% "
        f"(95% CI {100 * planner['ci_low']:.0f}-{100 * planner['ci_high']:.0f}%), random "
        f"{100 * random['success_rate']:.0f}%, {1000 * planner['median_plan_s']:.0f} ms per plan, "
        f"{planner['solves_per_episode']:g} plans per episode."
    )
    return report


def run(argv: list[str]) -> dict:
    """Evaluate from Python with the arguments of the command line.

    Args:
        argv: ``run=DIR [out=DIR] [key=value ...]``.

    Returns:
        The report of ``evaluate``.
    """
    run_dir, out, overrides = parse_args(argv)
    return evaluate(load_run_config(run_dir, overrides), run_dir, out or run_dir / "evaluate")


def main(argv: list[str] | None = None) -> None:
    """``tcwm-evaluate run=DIR [out=DIR] [key=value ...]``.

    Hydra's command line over the run's own config: ``--help`` lists its keys, ``--cfg job``
    prints it, ``-m`` sweeps (e.g. ``-m eval.seed=0,1,2``: one folder per job under ``out``).

    Args:
        argv: the command line; None: ``sys.argv[1:]``.

    Raises:
        SystemExit: (status 2) on a bad argument or an unknown config key.
    """
    argv = sys.argv[1:] if argv is None else list(argv)
    paths = [a for a in argv if a.partition("=")[0] in ("run", "out")]
    rest = [a for a in argv if a not in paths]
    args = get_args_parser().parse_args(rest)
    if not paths and (args.help or args.hydra_help):
        print(__doc__)
        return
    try:
        run_dir, out, _ = parse_args(paths)
        for job in sweep_jobs(args.overrides):  # bad keys and values fail here
            load_run_config(run_dir, job)
        out = out or run_dir / "evaluate"
        check_output_folder(out, "out")
    except (ConfigError, OverrideParseException) as err:
        sys.stderr.write(f"tcwm-evaluate: {err}\n")
        raise SystemExit(2) from None
    layout = {"run": {"dir": str(out)}, "sweep": {"dir": str(out), "subdir": "${hydra.job.num}"}}
    config = OmegaConf.merge(
        load_run_config(run_dir, []),
        {"hydra": {**layout, "job": {"chdir": False, "name": "evaluate"}}},
    )

    def task(cfg: DictConfig) -> None:
        evaluate(cfg, run_dir, Path(HydraConfig.get().runtime.output_dir))

    run_hydra("evaluate", task, rest, config=config)


if __name__ == "__main__":
    main()
