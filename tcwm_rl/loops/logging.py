"""The run's logger: TorchRL's loggers (``get_logger``) with the run's config as
hyperparameters and a wandb run that ``resume=true`` continues."""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from omegaconf import DictConfig, OmegaConf
from torchrl.record.loggers import CSVLogger, Logger, WandbLogger, get_logger

from tcwm_rl.utils import require, write_text_atomic

LOGGER_BACKENDS = ("csv", "wandb", "tensorboard", "mlflow")

# Backends that need a package beyond TorchRL: its module and tcwm_rl's extra share its name.
_OPTIONAL_BACKENDS = ("wandb", "tensorboard", "mlflow")

# The run folder's file holding the wandb run id, so that a resumed run logs to the same run.
WANDB_ID_FILE = "wandb_id"


def host_scalars(metrics: Mapping[str, torch.Tensor | float]) -> dict[str, float]:
    """``metrics`` as floats, the 0-d tensors among them read together: one host sync for
    all (an ``Updater.step``'s metrics stay on the device until logged)."""
    tensors = {k: v for k, v in metrics.items() if torch.is_tensor(v)}
    read = {}
    if tensors:
        stacked = torch.stack([v.detach().float().reshape(()) for v in tensors.values()])
        read = dict(zip(tensors, stacked.tolist(), strict=True))
    return {k: read[k] if k in read else float(v) for k, v in metrics.items()}


def flat_hparams(config: DictConfig | Mapping[str, Any]) -> dict[str, Any]:
    """``config`` (interpolations resolved) as one level of dotted keys.

    E.g. ``{"train.eval_every": 10000}``: the form every backend's ``log_hparams`` takes
    (TensorBoard's takes only int, float, str and bool values: a list becomes its text).

    Args:
        config: the run's config, nested.

    Returns:
        The flat mapping of dotted keys to values (None, int, float, str, bool or text).
    """
    if isinstance(config, DictConfig):
        config = OmegaConf.to_container(config, resolve=True)
    flat: dict[str, Any] = {}
    for key, value in config.items():
        if isinstance(value, Mapping):
            flat.update({f"{key}.{k}": v for k, v in flat_hparams(value).items()})
        elif value is None or isinstance(value, int | float | str | bool):
            flat[str(key)] = value
        else:
            flat[str(key)] = str(value)
    return flat


def _wandb_kwargs(out_dir: Path, wandb_mode: str, project: str, resume: bool) -> dict[str, Any]:
    """``wandb.init`` arguments; resuming, the run id saved in ``out_dir/wandb_id``."""
    kwargs: dict[str, Any] = {"offline": wandb_mode != "online", "project": project}
    id_file = out_dir / WANDB_ID_FILE
    if resume and id_file.is_file():
        kwargs["id"] = id_file.read_text().strip()
    return kwargs


def make_logger(
    backend: str,
    out_dir: str | Path,
    exp_name: str,
    wandb_mode: str = "offline",
    wandb_project: str = "tcwm_rl",
    *,
    config: DictConfig | Mapping[str, Any] | None = None,
    resume: bool = False,
) -> Logger:
    """The run's TorchRL logger (``torchrl.record.loggers.get_logger``) writing under ``out_dir``.

    CSV writes ``out_dir/<exp_name>/scalars/<name>.csv``, TensorBoard event files under
    ``out_dir/<exp_name>``, wandb ``out_dir/wandb`` (offline by default: no network needed;
    online with ``wandb_mode=online``), mlflow a file store at ``out_dir`` (mlflow >= 3.10
    refuses file stores unless ``MLFLOW_ALLOW_FILE_STORE`` is true: set unless the
    environment says otherwise; the store still works and needs no database). A new run
    (``resume=False``) logs ``config`` as hyperparameters (:func:`flat_hparams`) and
    writes the wandb run id to ``out_dir/wandb_id``; ``resume=True`` logs to the run of
    that id and leaves the hyperparameters logged at its start.

    Args:
        backend: one of ``LOGGER_BACKENDS``.
        out_dir: the folder the logger writes under.
        exp_name: the experiment's name.
        wandb_mode: ``online`` logs to wandb online; anything else offline.
        wandb_project: the wandb project.
        config: the run's config, logged as hyperparameters by a new run; None: none.
        resume: continue the run of the saved wandb id instead of starting a new one.

    Returns:
        The logger.

    Raises:
        ValueError: an unknown backend (the message lists the valid ones).
        ImportError: the backend's package is missing (the message names the extra).
    """
    if backend not in LOGGER_BACKENDS:
        raise ValueError(
            f"logger: unknown backend {backend!r}; valid: {', '.join(LOGGER_BACKENDS)}."
        )
    if backend in _OPTIONAL_BACKENDS:
        require(backend, backend, f"logger.backend={backend}")
    out_dir = Path(out_dir)
    kwargs = {}
    if backend == "wandb":
        kwargs["wandb_kwargs"] = _wandb_kwargs(out_dir, wandb_mode, wandb_project, resume)
    if backend == "mlflow":  # TorchRL's get_logger points mlflow at a file store
        os.environ.setdefault("MLFLOW_ALLOW_FILE_STORE", "true")
    logger = get_logger(backend, str(out_dir), exp_name, **kwargs)
    if isinstance(logger, WandbLogger):
        write_text_atomic(out_dir / WANDB_ID_FILE, logger.experiment.id)
    if config is not None and not resume:
        logger.log_hparams(flat_hparams(config))
    return logger


def trim_csv_scalars(logger: Logger | None, last_step: int) -> None:
    """Drop the rows after ``last_step`` from a CSV logger's scalar files.

    So a run resumed from a checkpoint at ``last_step`` logs the steps it replays once, not
    twice. A last line cut short by a kill (no newline) goes too. Each file is rewritten
    atomically (a killed trim leaves the old file); other backends are left alone (wandb and
    TensorBoard keep their own step history).

    Args:
        logger: the run's logger; anything but a CSV logger is left alone.
        last_step: the last step whose rows are kept.
    """
    if not isinstance(logger, CSVLogger):
        return
    for path in sorted((Path(logger.experiment.log_dir) / "scalars").rglob("*.csv")):
        lines = path.read_text().splitlines(keepends=True)
        kept = [
            line
            for line in lines
            if line.endswith("\n") and int(line.split(",", 1)[0]) <= last_step
        ]
        if len(kept) == len(lines):
            continue
        write_text_atomic(path, "".join(kept))
