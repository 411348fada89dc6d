"""The offline loop: replay buffer over a dataset -> loss -> optimiser, with logging,
atomic checkpoints and exact resume; BatchNorm statistics recomputed after training."""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import nn
from torch.optim.swa_utils import update_bn
from torchrl.data import TensorDictReplayBuffer
from torchrl.objectives import LossModule
from torchrl.record.loggers import Logger
from tqdm import tqdm

from tcwm_rl.loops.checkpoint import RunCheckpoint
from tcwm_rl.loops.logging import trim_csv_scalars
from tcwm_rl.loops.updater import Updater

LR_SCHEDULES = ("constant", "cosine")


@dataclass
class OfflineLoopConfig:
    """``steps`` gradient updates; log every ``log_every``, checkpoint every
    ``checkpoint_every`` (and at the end); gradient-norm clip ``grad_clip`` (0: off);
    learning rate ``lr_schedule`` (``constant``, or ``cosine`` from each group's lr to 0 at
    ``steps``) after a linear warm-up over ``warmup_steps``."""

    steps: int = 2000
    log_every: int = 100
    checkpoint_every: int = 1000
    grad_clip: float = 1.0
    progress: bool = True
    lr_schedule: str = "constant"
    warmup_steps: int = 0

    def __post_init__(self) -> None:
        if self.lr_schedule not in LR_SCHEDULES:
            raise ValueError(
                f"train.lr_schedule must be one of {LR_SCHEDULES}, got {self.lr_schedule!r}."
            )
        if self.warmup_steps < 0:
            raise ValueError(f"train.warmup_steps must be >= 0, got {self.warmup_steps}.")

    def lr_factor(self, update: int) -> float:
        """The multiplier of each group's base lr for update number ``update`` (0-based)."""
        warmup = min(1.0, (update + 1) / self.warmup_steps) if self.warmup_steps else 1.0
        if self.lr_schedule == "cosine":
            return warmup * 0.5 * (1.0 + math.cos(math.pi * min(update / self.steps, 1.0)))
        return warmup


class OfflineLoop:
    """Trains ``loss`` (any LossModule returning ``loss_*`` terms) on ``buffer.sample()``.

    Each update is one ``Updater`` step (the online loop's too): a batch (moved to
    ``device``), the ``loss_*`` terms summed (a NaN or inf term raises
    ``NonFiniteLossError``; the last checkpoint stays), backward, clip, the lr schedule of
    ``config``, ``optimizer.step()``. Scalars of the loss output go to ``logger`` under
    ``train/``. The checkpoint (``output_dir/checkpoint-<n>/``, ``RunCheckpoint``) holds the
    updater (loss modules, optimiser, update count), the logged history and the RNG state, so
    ``run(resume=True)`` continues exactly; ``meta`` is stored with it and must match on resume.
    """

    def __init__(
        self,
        loss: LossModule,
        buffer: TensorDictReplayBuffer,
        optimizer: torch.optim.Optimizer,
        config: OfflineLoopConfig,
        output_dir: str | Path,
        logger: Logger | None = None,
        meta: dict[str, Any] | None = None,
        device: str | torch.device = "cpu",
    ) -> None:
        self.loss, self.buffer, self.optimizer = loss, buffer, optimizer
        self.config, self.logger, self.meta = config, logger, dict(meta or {})
        self.output_dir, self.device = Path(output_dir), torch.device(device)
        self.updater = Updater(
            loss, {"model": optimizer}, grad_clip=config.grad_clip, lr_factor=config.lr_factor
        )
        self.history: list[dict[str, float]] = []
        self.checkpoints = RunCheckpoint(
            self.output_dir, self.meta, updater=self.updater, loop=self
        )
        self._saved_at = -1

    @property
    def num_updates(self) -> int:
        return self.updater.num_updates

    def update(self) -> dict[str, float]:
        """One gradient step; returns the loss output's scalars (and ``grad_norm``)."""
        return self.updater.step(self.buffer.sample().to(self.device))

    def run(self, resume: bool = False) -> dict[str, float]:
        """Train up to ``config.steps`` updates; returns the last update's scalars."""
        if resume:
            self.load()
            trim_csv_scalars(self.logger, self.num_updates)
        metrics: dict[str, float] = {}
        bar = tqdm(
            total=self.config.steps,
            initial=self.num_updates,
            desc="train",
            disable=not self.config.progress,
        )
        with bar:
            while self.num_updates < self.config.steps:
                metrics = self.update()
                bar.update(1)
                if self.num_updates % self.config.log_every == 0:
                    self._log(metrics)
                    bar.set_postfix(
                        {k: f"{v:.3g}" for k, v in metrics.items() if k.startswith("loss_")}
                    )
                if self.num_updates % self.config.checkpoint_every == 0:
                    self.save()
        if self._saved_at != self.num_updates:
            self.save()
        return metrics

    def _log(self, metrics: dict[str, float]) -> None:
        self.history.append({"update": self.num_updates, **metrics})
        if self.logger is not None:
            for key, value in metrics.items():
                self.logger.log_scalar(f"train/{key}", value, step=self.num_updates)

    def state_dict(self) -> dict[str, Any]:
        return {"history": self.history}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.history = list(state["history"])

    def save(self) -> Path:
        """Checkpoint now (also after ``run``: e.g. recomputed BatchNorm statistics)."""
        path = self.checkpoints.save(self.num_updates)
        self._saved_at = self.num_updates
        return path

    def load(self) -> None:
        self.checkpoints.load()
        self._saved_at = self.num_updates


def recalibrate_batchnorm(module: nn.Module, frames: torch.Tensor, batch_size: int = 256) -> int:
    """Recompute every BatchNorm's running statistics of ``module`` as the exact average
    over ``frames`` (``torch.optim.swa_utils.update_bn`` over ``batch_size`` chunks: train
    mode, no gradients), then leave it in eval mode; returns the number of BatchNorm layers.

    Running averages with momentum lag behind an encoder that is still changing fast, and
    eval-mode embeddings then drift away from the training-mode ones the predictor learnt
    on (seen on TwoRoom: latent norm 65 in eval vs 8 in training); an exact pass fixes it.
    """
    update_bn(frames.split(batch_size), module)
    module.eval()
    return sum(isinstance(m, nn.modules.batchnorm._BatchNorm) for m in module.modules())
