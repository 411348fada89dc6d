"""The recipes' configs: compose one from the package's ``tcwm_rl/configs/<recipe>/`` with
errors that name the bad key or option and list what is valid, check its values
(``validation``) and its output folder before anything is written, and run a recipe as a hydra
app (hydra's whole command line: ``--help``, ``--cfg job``, ``-m`` sweeps)."""

from __future__ import annotations

import itertools
import os
import sys
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import hydra
import torch
from hydra._internal.utils import get_args_parser
from hydra.core.config_store import ConfigStore
from hydra.core.global_hydra import GlobalHydra
from hydra.core.override_parser.overrides_parser import OverridesParser
from hydra.errors import ConfigCompositionException, MissingConfigException, OverrideParseException
from hydra.utils import instantiate
from omegaconf import DictConfig, ListConfig, OmegaConf
from tensordict.nn import TensorDictModuleBase
from torch import nn
from torchrl.record.loggers import Logger

from tcwm_rl.data import DatasetError
from tcwm_rl.loops import NonFiniteLossError, make_logger
from tcwm_rl.modules import DynamicsEnsemble
from tcwm_rl.planners import UncertaintyPenalty
from tcwm_rl.recipes import tdmpc_settings  # noqa: F401  (registers the tdmpc_* resolvers)
from tcwm_rl.recipes.validation import ConfigError, validate_config
from tcwm_rl.utils import CheckpointError, find_checkpoint

CONFIGS_DIR = Path(__file__).resolve().parent.parent / "configs"
# Errors whose message names what is wrong and what would work: a job ends on them with the
# message alone
NAMED_ERRORS = (ConfigError, DatasetError, CheckpointError, NonFiniteLossError)


class OutputFolderError(ConfigError):
    """A run's output folder cannot be written."""


def _slug(value: Any) -> str:
    """A config value as one folder name: ``dmc/cartpole-swingup`` -> ``dmc_cartpole-swingup``;
    a list's items joined by ``+``."""
    if isinstance(value, ListConfig | list | tuple):
        return "+".join(_slug(item) for item in value)
    return str(value).replace("/", "_")


# The recipes' YAML names its default run folder with these (``output_dir``, hydra's run dir).
OmegaConf.register_new_resolver("tcwm_slug", _slug, replace=True)
OmegaConf.register_new_resolver("tcwm_abspath", lambda p: os.path.abspath(str(p)), replace=True)


def config_dir(recipe: str | Path) -> Path:
    """The config folder of a recipe inside the package.

    Args:
        recipe: a recipe name (``tdmpc``, ``lewm``, ...) or a path to a config folder.

    Returns:
        The config folder of ``recipe`` inside the package, or ``recipe`` itself when it is a
        path to a folder.

    Raises:
        ConfigError: if the recipe has no configs, listing the known recipes.
    """
    path = Path(recipe)
    if path.is_dir():
        return path.resolve()
    found = CONFIGS_DIR / str(recipe)
    if not found.is_dir():
        known = sorted(p.name for p in CONFIGS_DIR.iterdir() if p.is_dir())
        raise ConfigError(f"recipe {recipe!r} has no configs; known recipes: {', '.join(known)}.")
    return found


def _groups(folder: Path) -> dict[str, list[str]]:
    return {
        d.name: sorted(p.stem for p in d.glob("*.yaml"))
        for d in sorted(folder.iterdir())
        if d.is_dir()
    }


@contextmanager
def _only_hydra_entries_in_config_store() -> Iterator[None]:
    """Hide non-hydra entries of hydra's global ConfigStore while composing: importing
    ``torchrl.trainers.algorithms.configs`` registers groups named ``env``, ``model``,
    ``loss``, ... that would otherwise shadow this project's keys of the same names."""
    store = ConfigStore.instance()
    saved = store.repo
    store.repo = {k: v for k, v in saved.items() if k == "hydra" or k.startswith("_dummy")}
    try:
        yield
    finally:
        store.repo = saved


def compose_config(
    recipe: str | Path, config_name: str = "config", overrides: Sequence[str] = ()
) -> DictConfig:
    """Compose ``<recipe's config folder>/config_name.yaml`` with ``overrides`` (``key=value``).

    Args:
        recipe: a recipe name (``tdmpc``, ``lewm``, ``tcwm``, ``collect``) or a config folder.
        config_name: the primary config file's name, without ``.yaml``.
        overrides: hydra overrides, e.g. ``["model=1M", "planner.num_samples=128"]``.

    Returns:
        The composed config, read-only and struct-locked.

    Raises:
        ConfigError: an unknown key or group option, naming it and listing the valid keys and
            the options of every group.

    Example:
        >>> compose_config("tdmpc", overrides=["model=1M"]).model.latent_dim
        128
    """
    folder = config_dir(recipe)
    GlobalHydra.instance().clear()
    try:
        with (
            _only_hydra_entries_in_config_store(),
            hydra.initialize_config_dir(config_dir=str(folder), version_base="1.3"),
        ):
            try:
                cfg = hydra.compose(config_name, overrides=list(overrides))
            except (ConfigCompositionException, MissingConfigException, ValueError) as err:
                groups = _groups(folder)
                keys = sorted(k for k in hydra.compose(config_name) if k not in groups)
                options = "; ".join(f"{g}: {', '.join(v)}" for g, v in groups.items())
                cause = err.__cause__ or err
                raise ConfigError(
                    f"bad config override ({cause}). Valid keys: {', '.join(keys)}. "
                    f"Config groups and their options: {options}. Nested keys are written "
                    "with dots, e.g. planner.num_samples=256."
                ) from err
    finally:
        GlobalHydra.instance().clear()
    OmegaConf.set_readonly(cfg, True)
    return cfg


def sweep_jobs(overrides: Sequence[str]) -> Iterator[list[str]]:
    """The jobs whose configs stand for a sweep's, first the first job.

    The first job takes every sweep's (``seed=1,2,3``, ``range(...)``) first value; then, for
    each sweep in turn, one job per other value with every other sweep at its first value. So
    each value of the command line is in a job, in as many jobs as there are values, not in
    hydra's product of them all. Hydra's own keys (``hydra.*``) are left out.

    Args:
        overrides: the command line's overrides.

    Yields:
        One job's overrides at a time.
    """
    parsed = OverridesParser.create().parse_overrides(list(overrides))
    values = [
        [f"{o.get_key_element()}={v}" for v in o.sweep_string_iterator()]
        if o.is_sweep_override()
        else [o.input_line]
        for o in parsed
        if not o.is_hydra_override()
    ]
    first = [v[0] for v in values]
    yield first
    for i, options in enumerate(values):
        for option in options[1:]:
            yield [*first[:i], option, *first[i + 1 :]]


def check_output_folder(folder: str | Path, key: str) -> None:
    """Check that the folder ``key`` names can be written (made, when it does not exist yet).

    Writes nothing: the folder (or, if it does not exist yet, the nearest folder above it that
    does, where it would be made) and every folder inside an existing one must be folders this
    process may write to (``os.access``, which also sees a read-only file system).

    Args:
        folder: the output folder.
        key: the config key naming it (``output_dir``, ``out``).

    Raises:
        OutputFolderError: naming the key, the folder and the part that cannot be written.
    """
    path = Path(folder).absolute()
    existing = path
    while not existing.exists():  # also False below a regular file
        existing = existing.parent
    if not existing.is_dir():
        raise OutputFolderError(
            f"{key}={folder}: {existing} is a file, so the folder cannot be made; set {key} to a "
            "folder path."
        )
    inside = [existing]
    if existing == path:  # a run to continue: its checkpoints and logs are rewritten
        inside += [Path(root) / d for root, dirs, _ in os.walk(path) for d in dirs]
    for node in inside:
        if not os.access(node, os.W_OK | os.X_OK):
            raise OutputFolderError(
                f"{key}={folder}: {node} is not writable; set {key} to a writable folder (or "
                "make it writable)."
            )


def check_run_folder(cfg: DictConfig) -> None:
    """Check the run folder: writable, and what ``resume=true`` and ``eval_only=true`` need.

    ``cfg.output_dir`` must be writable (``check_output_folder``), fresh or continued. Both flags
    need a checkpoint in ``cfg.output_dir`` (or, for ``eval_only``, a ``checkpoint=`` file), and
    they exclude each other.

    Args:
        cfg: the run's config.

    Raises:
        FileNotFoundError: if the checkpoint a flag needs is missing, saying what to set.
        ValueError: if the flags conflict (or ``checkpoint=`` comes without ``eval_only=true``),
            saying what to set.
        OutputFolderError: if ``cfg.output_dir`` cannot be written.
    """
    if cfg.get("eval_only") and cfg.get("resume"):
        raise ValueError("eval_only=true and resume=true: set one (evaluate or continue training).")
    check_output_folder(cfg.output_dir, "output_dir")
    if cfg.get("checkpoint"):  # a reference implementation's checkpoint file, evaluated
        if not cfg.get("eval_only"):
            raise ValueError(
                f"checkpoint={cfg.checkpoint}: a reference checkpoint is evaluated, not trained "
                "on; add eval_only=true."
            )
        if not Path(cfg.checkpoint).exists():
            raise FileNotFoundError(f"checkpoint={cfg.checkpoint}: no such file (or folder).")
        return
    advice = {
        "resume": "run without resume or set output_dir to the folder of the run to continue.",
        "eval_only": "set output_dir to the folder of a run (and env, obs, model to that run's).",
    }
    for flag, what_to_do in advice.items():
        if cfg.get(flag):
            try:
                find_checkpoint(cfg.output_dir)
            except CheckpointError:
                raise FileNotFoundError(
                    f"{flag}=true but '{cfg.output_dir}' holds no checkpoint (checkpoint-<n>/); "
                    f"{what_to_do}"
                ) from None


def check_command_line(
    recipe: str, argv: Sequence[str], check: Callable[[DictConfig], None] | None = None
) -> None:
    """Check the jobs of the command line before hydra starts (and writes a run folder).

    Composes each job of ``sweep_jobs`` (one, without ``-m``), checks its values
    (``validate_config``) and runs ``check`` on it: an unknown key or option, a bad value, or a
    config ``check`` refuses exits with the message (hydra's and ours), no traceback. ``--help``
    and ``--cfg`` only compose.

    Args:
        recipe: the recipe whose configs compose the job.
        argv: the command line.
        check: run on each composed job; None: no check.

    Raises:
        SystemExit: (status 2) on an unknown key or option, a bad value, or a config ``check``
            refuses.
    """
    args = get_args_parser().parse_args(list(argv))
    only_compose = args.help or args.hydra_help or args.cfg
    try:
        for job in itertools.islice(sweep_jobs(args.overrides), 1 if only_compose else None):
            cfg = compose_config(recipe, overrides=job)
            if not only_compose:
                validate_config(cfg, recipe)
                if check is not None:
                    check(cfg)
    except (ConfigError, OverrideParseException, ValueError, FileNotFoundError) as err:
        sys.stderr.write(f"tcwm-{recipe}: {err}\n")
        raise SystemExit(2) from None


def run_hydra(
    app: str,
    task: Callable[[DictConfig], object],
    argv: Sequence[str],
    config_dir: Path | None = None,
    config: DictConfig | None = None,
) -> None:
    """Run ``task(cfg)`` under ``@hydra.main`` on the command line ``argv``.

    The config is ``config_dir/config.yaml`` or the in-memory ``config`` (given to hydra through
    its ConfigStore). One of the package's named errors (``NAMED_ERRORS``: a damaged dataset or
    checkpoint, a bad value, a NaN) ends the job with its message on one line and exit status 1
    instead of hydra's traceback.

    Args:
        app: names the program (``tcwm-<app>``) in hydra's help.
        task: called with the config of each job.
        argv: the command line.
        config_dir: the folder holding ``config.yaml``.
        config: the in-memory config; None: ``config_dir/config.yaml``.
    """
    name = "config" if config is None else f"tcwm_{app}_config"

    @hydra.main(
        version_base="1.3",
        config_path=None if config_dir is None else str(config_dir),
        config_name=name,
    )
    def _hydra_main(cfg: DictConfig) -> None:
        OmegaConf.set_readonly(cfg, True)
        try:
            task(cfg)
        except NAMED_ERRORS as err:  # their message says what is wrong: no traceback wall
            sys.stderr.write(f"tcwm-{app}: {type(err).__name__}: {err}\n")
            raise SystemExit(1) from None

    saved_argv, sys.argv = sys.argv, [f"tcwm-{app}", *argv]
    try:
        with _only_hydra_entries_in_config_store():
            if config is not None:
                ConfigStore.instance().store(name=name, node=config)
            _hydra_main()
    finally:
        sys.argv = saved_argv


def hydra_app(
    recipe: str,
    task: Callable[[DictConfig], object],
    check: Callable[[DictConfig], None] | None = None,
) -> Callable[..., None]:
    """A console entry point running ``task(cfg)`` under ``@hydra.main``.

    It runs over the recipe's package configs.

    Args:
        recipe: the config folder's name under ``tcwm_rl/configs/``.
        task: called with the composed (read-only) config of each job.
        check: run on each job of the command line (``sweep_jobs``) before anything is written,
            after its values passed ``validate_config`` (e.g. ``check_run_folder``); a
            ``ValueError`` or ``FileNotFoundError`` it raises ends the program with its message.

    Returns:
        ``main(argv=None)``: runs hydra on ``argv`` (default ``sys.argv[1:]``).
    """

    def main(argv: Sequence[str] | None = None) -> None:
        argv = sys.argv[1:] if argv is None else list(argv)
        check_command_line(recipe, argv, check)
        run_hydra(recipe, task, argv, config_dir=config_dir(recipe))

    return main


def build_parts(
    parts_cfg: DictConfig | None,
    args: Mapping[str, Mapping[str, Any]],
    ensembles: Mapping[str, int] | None = None,
) -> dict[str, Any]:
    """Build the parts named in a config's ``model.parts``.

    Each node (``{_target_: ..., key: value}``) is called with its keys plus ``args[name]``
    (what the recipe knows: sizes, dims); a part with ``ensembles[name]`` = K > 1 is built K
    times, each with its own initialisation, as one ``DynamicsEnsemble``
    (``model.dynamics_ensemble``).

    Args:
        parts_cfg: ``cfg.model.parts``; None (a config from before parts were named) builds none,
            so the model builder uses its defaults.
        args: part name -> keyword arguments the recipe passes to it.
        ensembles: part name -> its members (1: the part itself).

    Returns:
        Part name -> the built part.

    Raises:
        ConfigError: if a part is one the recipe does not have, naming the ones it has, or an
            ensemble's part is a TensorDictModule (its members must be plain modules).
    """
    parts = {}
    for name, node in (parts_cfg or {}).items():
        if name not in args:
            raise ConfigError(
                f"model.parts.{name}: this recipe has no such part; its parts are "
                f"{', '.join(args)}."
            )
        members = [
            instantiate(node, _partial_=True)(**args[name])
            for _ in range(max(1, (ensembles or {}).get(name, 1)))
        ]
        if len(members) > 1 and any(isinstance(m, TensorDictModuleBase) for m in members):
            raise ConfigError(
                f"model.dynamics_ensemble={len(members)}: model.parts.{name} builds a "
                "TensorDictModule; an ensemble takes a part that returns a plain nn.Module."
            )
        parts[name] = members[0] if len(members) == 1 else DynamicsEnsemble(members)
    return parts


def with_uncertainty_penalty(cfg: DictConfig, cost: nn.Module, world_model: nn.Module) -> nn.Module:
    """``cost``, plus ``cfg.uncertainty_penalty`` x the dynamics ensemble's disagreement along
    each imagined path when that is > 0 (``planners.UncertaintyPenalty``).

    Args:
        cfg: a recipe's config.
        cost: the planner's cost.
        world_model: the model planned with.

    Returns:
        The cost, penalised or as it was.

    Raises:
        ConfigError: if the penalty is asked of a model without a dynamics ensemble.
    """
    weight = float(cfg.get("uncertainty_penalty", 0.0))
    if weight == 0:
        return cost
    if not isinstance(world_model.dynamics.module, DynamicsEnsemble):
        raise ConfigError(
            f"uncertainty_penalty={weight} reads a dynamics ensemble's disagreement: train the "
            "run with model.dynamics_ensemble=K (K >= 2), or set uncertainty_penalty=0."
        )
    return UncertaintyPenalty(cost, world_model, weight)


def build_proposal(cfg: DictConfig) -> nn.Module | None:
    """Build the planner's candidate proposal of ``cfg.proposal``.

    The node (``{_target_: ..., key: value}``) is called with its keys.

    Args:
        cfg: the recipe's config.

    Returns:
        The proposal; None for a config without one (the planner's default, Gaussian).
    """
    node = cfg.get("proposal")
    return None if node is None else instantiate(node)


def run_logger(cfg: DictConfig, out: Path, resume: bool) -> Logger:
    """The logger of ``cfg.logger`` writing under the run folder ``out``.

    A new run (not ``resume``) logs the whole config as hyperparameters, a resumed wandb run
    continues.

    Args:
        cfg: the run's config.
        out: the run folder.
        resume: whether the run is resumed.

    Returns:
        The logger.
    """
    return make_logger(
        cfg.logger.backend,
        out,
        "logs",
        cfg.logger.wandb_mode,
        cfg.logger.project,
        config=cfg,
        resume=resume,
    )


def resolve_device(name: str) -> torch.device:
    """Map a ``device`` config value to a torch device.

    Args:
        name: the ``device`` config value: ``auto`` (picks CUDA when present), ``cpu``, ``cuda``
            or ``cuda:N``.

    Returns:
        The torch device.

    Raises:
        ValueError: if ``name`` is not one of those values.
    """
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name not in ("cpu", "cuda") and not name.startswith("cuda:"):
        raise ValueError(f"device: unknown value {name!r}; valid: auto, cpu, cuda, cuda:N.")
    return torch.device(name)


def loss_check_every(value: int | str, log_every: int, device: torch.device) -> int:
    """``train.check_every``: the updates between two reads of the loss terms on the host
    (``Updater.check_losses``); ``auto``: 1 on CPU (reading costs nothing there), else
    ``log_every`` (an update then issues no host sync until the loop logs)."""
    if value != "auto":
        return int(value)
    return 1 if device.type == "cpu" else int(log_every)
