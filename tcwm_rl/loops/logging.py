"""Logger factory over TorchRL's loggers (CSV by default, wandb, TensorBoard)."""

from __future__ import annotations

from pathlib import Path

from torchrl.record.loggers import CSVLogger, Logger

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
        try:
            from torchrl.record.loggers.wandb import WandbLogger
        except ImportError as err:  # pragma: no cover - depends on the extra
            raise ImportError("logger=wandb needs wandb: pip install 'tcwm_rl[wandb]'.") from err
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
