"""Logger factory over TorchRL's loggers (CSV by default, wandb, TensorBoard)."""

from __future__ import annotations

from pathlib import Path

from torchrl.record.loggers import CSVLogger, Logger

from tcwm_rl.utils import require, write_text_atomic

LOGGER_BACKENDS = ("csv", "wandb", "tensorboard")


def make_logger(
    backend: str,
    out_dir: str | Path,
    exp_name: str,
    wandb_mode: str = "offline",
    wandb_project: str = "tcwm_rl",
) -> Logger:
    """A TorchRL logger writing under ``out_dir``; ``backend`` is one of ``LOGGER_BACKENDS``.

    CSV writes ``out_dir/<exp_name>/scalars/<name>.csv``; wandb runs offline by default (no
    network needed) and online with ``wandb_mode=online``.
    """
    out_dir = str(out_dir)
    if backend == "csv":
        return CSVLogger(exp_name=exp_name, log_dir=out_dir)
    if backend == "wandb":
        require("wandb", "wandb", "logger=wandb")
        from torchrl.record.loggers.wandb import WandbLogger

        return WandbLogger(
            exp_name=exp_name,
            save_dir=out_dir,
            project=wandb_project,
            offline=wandb_mode != "online",
        )
    if backend == "tensorboard":
        from torchrl.record.loggers.tensorboard import TensorboardLogger

        return TensorboardLogger(exp_name=exp_name, log_dir=out_dir)
    raise ValueError(f"logger: unknown backend {backend!r}; valid: {', '.join(LOGGER_BACKENDS)}.")


def trim_csv_scalars(logger: Logger | None, last_step: int) -> None:
    """Drop the rows after ``last_step`` from a CSV logger's scalar files, so that a run
    resumed from a checkpoint at ``last_step`` logs the steps it replays once, not twice.
    A last line cut short by a kill (no newline) goes too.

    Each file is rewritten atomically (a killed trim leaves the old file); other backends
    are left alone (wandb and TensorBoard keep their own step history).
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
