"""The offline loop: replay buffer over a dataset -> loss -> optimiser, with a torch lr
scheduler, optional bf16 autocast, logging, atomic checkpoints and exact resume; BatchNorm
statistics recomputed after training."""

from __future__ import annotations

import sys
import time
import warnings
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDictBase
from torch import distributed as dist
from torch import nn
from torch.optim.swa_utils import update_bn
from torchrl.checkpoint import StopOnSignal
from torchrl.data import SliceSampler, TensorDictReplayBuffer
from torchrl.objectives import LossModule
from torchrl.record.loggers import Logger
from tqdm import tqdm

from tcwm_rl.loops.checkpoint import RunCheckpoint
from tcwm_rl.loops.distributed import (
    SINGLE,
    Ranks,
    agree_min,
    any_rank,
    gather_rng_states,
    leave_distributed,
    rank_seed,
    restore_rank_rng,
    wrap_loss,
)
from tcwm_rl.loops.logging import host_scalars, trim_csv_scalars
from tcwm_rl.loops.lr_schedule import LR_SCHEDULES, make_lr_scheduler, warmup_length
from tcwm_rl.loops.lr_schedule import lr_factor as schedule_factor
from tcwm_rl.loops.resume import say_finished
from tcwm_rl.loops.stopping import RunStopped, notice_stop
from tcwm_rl.loops.updater import Updater
from tcwm_rl.utils.checkpoint import find_checkpoint

SCHEDULE_INTERVALS = ("step", "epoch")
PRECISIONS = ("fp32", "bf16")


def _check_count(name: str, value: int | None) -> None:
    if value is not None and (isinstance(value, bool) or not isinstance(value, int) or value < 1):
        raise ValueError(f"{name} must be an integer >= 1 or null, got {value!r}.")


@dataclass
class OfflineLoopConfig:
    """How long and how the offline loop trains (the ``train:`` section of a goal recipe).

    Length: ``steps`` gradient updates, or ``epochs`` x ``steps_per_epoch`` (an epoch is
    ``floor(training windows / batch)`` updates, as LeWM's ``DataLoader`` with
    ``drop_last``; ``OfflineLoop`` sets ``steps_per_epoch`` from its buffer, counting
    ``window_offsets`` window starts per row: ``epoch_steps``). Exactly one of ``steps`` and
    ``epochs`` is set: with both, neither wins (a ``ValueError``).

    Learning rate: ``lr_schedule`` (``lr_schedule.lr_factor``: ``constant``, ``cosine`` or
    LeWM's ``warmup_cosine``) over ``total_steps`` positions with a warm-up of
    ``warmup_steps`` or, when that is 0, ``max(1, int(warmup_fraction * total_steps))``
    positions (not both); the scheduler steps after every update (``schedule_interval:
    step``) or after every epoch (``epoch``: the positions are still counted in updates, as
    LeWM's config sizes them; see docs/lewm.md). ``precision``: ``fp32``, or ``bf16``
    autocast on the device type around each update (fp32 weights and optimiser state, as
    Lightning's ``bf16-mixed``).

    Args:
        steps: the number of gradient updates; None: counted in ``epochs``.
        log_every: log every ``log_every`` updates.
        checkpoint_every: checkpoint every ``checkpoint_every`` updates (and at the end).
        grad_clip: the gradient-norm clip; 0: off.
        progress: show a progress bar.
        lr_schedule: ``constant``, ``cosine`` or ``warmup_cosine`` (``lr_schedule.LR_SCHEDULES``).
        warmup_steps: the warm-up in scheduler positions (>= 0; 0: from ``warmup_fraction``).
        epochs: the number of epochs; None: counted in ``steps``.
        warmup_fraction: the warm-up as a fraction of ``total_steps``, in [0, 1).
        schedule_interval: ``step`` or ``epoch``, when the scheduler steps.
        precision: ``fp32`` or ``bf16``.
        check_every: check the loss terms finite every this many updates (``Updater``).
        window_offsets: the window starts counted per row of an epoch (>= 1).
        steps_per_epoch: updates per epoch (>= 1); None: set by ``OfflineLoop``.
        keep_checkpoints: the newest checkpoints kept in the run folder (>= 1).

    Raises:
        ValueError: if not exactly one of ``steps`` and ``epochs`` is set, a count is not an
            integer >= 1 (or null), both warm-ups are set, or a setting is out of its range
            or not one of its choices.
    """

    steps: int | None = 2000
    log_every: int = 100
    checkpoint_every: int = 1000
    grad_clip: float = 1.0
    progress: bool = True
    lr_schedule: str = "constant"
    warmup_steps: int = 0
    epochs: int | None = None
    warmup_fraction: float = 0.0
    schedule_interval: str = "step"
    precision: str = "fp32"
    check_every: int = 1
    window_offsets: int = 1
    steps_per_epoch: int | None = None
    keep_checkpoints: int = 2

    def __post_init__(self) -> None:
        if (self.steps is None) == (self.epochs is None):
            raise ValueError(
                f"set exactly one of train.steps (updates) and train.epochs (passes over the "
                f"training windows), the other null; got steps={self.steps}, "
                f"epochs={self.epochs} (e.g. train.epochs=null to count updates)."
            )
        _check_count("train.steps", self.steps)
        _check_count("train.epochs", self.epochs)
        _check_count("steps_per_epoch", self.steps_per_epoch)
        _check_count("window_offsets", self.window_offsets)
        if self.lr_schedule not in LR_SCHEDULES:
            raise ValueError(
                f"train.lr_schedule must be one of {LR_SCHEDULES}, got {self.lr_schedule!r}."
            )
        if self.warmup_steps < 0:
            raise ValueError(f"train.warmup_steps must be >= 0, got {self.warmup_steps}.")
        if not 0.0 <= self.warmup_fraction < 1.0:
            raise ValueError(
                f"train.warmup_fraction must be in [0, 1), got {self.warmup_fraction}."
            )
        if self.warmup_steps > 0 and self.warmup_fraction > 0:
            raise ValueError(
                f"set one of train.warmup_steps ({self.warmup_steps}) and "
                f"train.warmup_fraction ({self.warmup_fraction}), the other 0."
            )
        if self.schedule_interval not in SCHEDULE_INTERVALS:
            raise ValueError(
                f"train.schedule_interval must be one of {SCHEDULE_INTERVALS}, "
                f"got {self.schedule_interval!r}."
            )
        if self.precision not in PRECISIONS:
            raise ValueError(
                f"train.precision must be one of {PRECISIONS}, got {self.precision!r}."
            )

    @property
    def needs_epoch_size(self) -> bool:
        """Whether the length or the schedule is counted in epochs."""
        return self.epochs is not None or self.schedule_interval == "epoch"

    @property
    def total_steps(self) -> int:
        """The number of updates (``steps``, or ``epochs x steps_per_epoch``).

        Raises:
            ValueError: if counted in epochs without ``steps_per_epoch``.
        """
        if self.steps is not None:
            return self.steps
        if self.steps_per_epoch is None:
            raise ValueError("train.epochs needs steps_per_epoch (set by OfflineLoop).")
        return self.epochs * self.steps_per_epoch

    @property
    def warmup(self) -> int:
        """Warm-up length in scheduler positions."""
        return warmup_length(self.total_steps, self.warmup_steps, self.warmup_fraction)

    def lr_factor(self, position: int) -> float:
        """The multiplier of each group's base lr at scheduler position ``position``.

        Args:
            position: the scheduler position (0-based).

        Returns:
            The multiplier (``lr_schedule.lr_factor``).
        """
        return schedule_factor(self.lr_schedule, position, self.total_steps, self.warmup)


def epoch_steps(buffer: TensorDictReplayBuffer, window_offsets: int = 1) -> int:
    """Updates per epoch of a window buffer (``SliceSampler`` with ``slice_len`` ``W``).

    Its training windows over the windows per batch, rounded down (``drop_last``). A
    trajectory of ``n >= W`` rows holds ``(n - W) * window_offsets + 1`` windows: with
    ``window_offsets`` the frame skip ``k`` that is the count of LeWM's clips
    (``stable_worldmodel/data/dataset.py``: one clip of ``W * k`` env steps starting at every
    env step of an episode of ``n * k``); with 1, the distinct windows of model steps that
    the sampler draws.

    Args:
        buffer: the window buffer.
        window_offsets: the window starts counted per row.

    Returns:
        The number of updates per epoch.

    Raises:
        ValueError: if the buffer's sampler is not a ``SliceSampler`` with ``slice_len``, or
            there is no whole batch.
    """
    sampler = buffer.sampler
    if not isinstance(sampler, SliceSampler) or sampler.slice_len is None:
        raise ValueError(
            "train.epochs and train.schedule_interval=epoch count passes over the windows of a "
            f"window buffer (SliceSampler with slice_len), got {type(sampler).__name__}; "
            "set train.steps instead."
        )
    window = sampler.slice_len
    trajectories = buffer.storage[:].get(sampler.traj_key)
    _, lengths = torch.unique_consecutive(trajectories, return_counts=True)
    lengths = lengths[lengths >= window]
    windows = int(((lengths - window) * window_offsets + 1).sum())
    batch = buffer.batch_size // window
    if windows < batch:
        raise ValueError(
            f"train.epochs: an epoch is floor(windows / batch) updates, but the training "
            f"episodes hold {windows} windows of {window} steps for a batch of {batch}: "
            "collect more episodes, lower batch_size, or set train.steps."
        )
    return windows // batch


class OfflineLoop:
    """Trains ``loss`` (any LossModule returning ``loss_*`` terms) on ``buffer.sample()``.

    Each update is one ``Updater`` step (the online loop's too): a batch (moved to
    ``device``), the ``loss_*`` terms summed (a NaN or inf term raises
    ``NonFiniteLossError``; the last checkpoint stays), backward, clip, ``optimizer.step()``,
    all under bf16 autocast with ``config.precision=bf16`` (as Lightning's ``bf16-mixed``
    runs LeWM's manual-optimisation ``training_step``); then the lr scheduler
    (``lr_schedule.make_lr_scheduler``) steps per ``config.schedule_interval``. Scalars of
    the loss output, ``grad_norm``, ``lr`` (the first group's, of that update), ``lr_factor``
    and ``update_s`` (the wall seconds per update since the last log, saves included) go to
    ``logger`` under ``train/``. The checkpoint
    (``output_dir/checkpoint-<n>/``, ``RunCheckpoint``) holds the updater (loss modules,
    optimiser, update count), the logged history, the scheduler and the RNG state, so
    ``run(resume=True)`` continues exactly; ``meta`` is stored with it and must match on resume.
    Each save first checks the weights and moments finite (``Updater.check_finite``), so no
    checkpoint keeps a blown-up model. SIGINT or SIGTERM during ``run`` (TorchRL's
    ``StopOnSignal``) stops it after the update in flight, saved (``RunStopped``, exit code
    130 / 143). A resumed run takes the optimiser settings that the config changed since the
    checkpoint (``optim.lr=...``: the scheduler follows the new base lr; said on stderr); a finished one trains, logs and saves nothing, says so and sets
    ``resumed_finished`` (the recipes then skip what followed training, when it is done).

    Args:
        loss: the LossModule to train, returning ``loss_*`` terms.
        buffer: the replay buffer over the dataset that batches are sampled from.
        optimizer: the optimiser of the loss's parameters.
        config: how long and how to train.
        output_dir: the run folder the checkpoints go to.
        logger: the run's logger; None: no logging.
        meta: the run's identity stored with the checkpoint; None: empty.
        device: the device batches are moved to.
        ranks: this process's place under ``torchrun`` (``distributed.start_distributed``);
            ``SINGLE``: one process.

    Under several ranks (``torchrun``): ``buffer`` holds this rank's share of the episodes
    (``distributed.shard_episodes``) and samples with its own seed (``rank_seed``); the loss
    runs under ``DistributedDataParallel`` (gradients averaged, so ``batch_size`` is per rank
    as under Lightning's DDP); an epoch is the fewest updates of any rank's share; every rank
    stops at the same update on a signal; only rank 0 writes checkpoints (with every rank's
    RNG state, so a resumed run samples on as it would have, on any number of ranks) and
    shows the bar, and the recipe gives only rank 0 a logger.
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
        ranks: Ranks = SINGLE,
    ) -> None:
        if config.needs_epoch_size:
            steps = agree_min(epoch_steps(buffer, config.window_offsets), ranks)
            config = replace(config, steps_per_epoch=steps)
        self.loss, self.buffer, self.optimizer = loss, buffer, optimizer
        self.config, self.logger, self.meta = config, logger, dict(meta or {})
        self.output_dir, self.device = Path(output_dir), torch.device(device)
        self.ranks = ranks
        if ranks.distributed:  # the ranks drew the same until here: each samples on its own
            torch.manual_seed(rank_seed(torch.initial_seed(), ranks))
        self.updater = Updater(
            loss,
            {"model": optimizer},
            grad_clip=config.grad_clip,
            forward=wrap_loss(loss, ranks, self.device),
            check_every=config.check_every,
        )
        self._rank_rng: list[torch.Tensor] = []  # each rank's, from the checkpoint loaded
        self._left_rng: list[torch.Tensor] = []  # ranks > 0's at their end (end_distributed)
        self.scheduler = make_lr_scheduler(
            optimizer, config.lr_schedule, config.total_steps, config.warmup
        )
        self.history: list[dict[str, float]] = []
        self.checkpoints = RunCheckpoint(
            self.output_dir,
            self.meta,
            keep_checkpoints=config.keep_checkpoints,
            updater=self.updater,
            loop=self,
        )
        self._saved_at = -1
        self.resumed_finished = False  # run(resume=True) found the run already at its end
        self._scheduler_state: dict[str, Any] | None = None

    @property
    def num_updates(self) -> int:
        return self.updater.num_updates

    def _schedule_position(self, updates: int) -> int:
        """The scheduler position after ``updates`` updates."""
        if self.config.schedule_interval == "epoch":
            return updates // self.config.steps_per_epoch
        return updates

    def update(self) -> dict[str, torch.Tensor | float]:
        """One gradient step on a buffer sample (``step``)."""
        return self.step(self.buffer.sample().to(self.device))

    def step(self, batch: TensorDictBase) -> dict[str, torch.Tensor | float]:
        """One gradient step on ``batch`` (on the loop's device), the lr schedule following.

        Returns:
            The loss output's scalars (0-d tensors, unread), ``grad_norm``, ``lr`` and
            ``lr_factor``.
        """
        lr = self.optimizer.param_groups[0]["lr"]
        factor = self.config.lr_factor(self.scheduler.last_epoch)
        bf16 = self.config.precision == "bf16"
        # a loss with ``report_diagnostics`` (JEPALoss: an SVD) computes its costly
        # diagnostics on the updates this loop logs only
        costly = hasattr(self.loss, "report_diagnostics")
        if costly:
            self.loss.report_diagnostics = (self.num_updates + 1) % self.config.log_every == 0
        try:
            with torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=bf16):
                metrics = self.updater.step(batch)
        finally:
            if costly:
                self.loss.report_diagnostics = True
        if self._schedule_position(self.num_updates) > self.scheduler.last_epoch:
            self.scheduler.step()
        return {**metrics, "lr": lr, "lr_factor": factor}

    def run(self, resume: bool = False) -> dict[str, float]:
        """Train up to ``config.total_steps`` updates.

        Args:
            resume: continue from the newest checkpoint.

        Returns:
            The last update's scalars (none for a finished run resumed).

        Raises:
            RunStopped: SIGINT or SIGTERM (TorchRL's ``StopOnSignal``) stopped the run after
                an update, with its checkpoint saved; ``resume=true`` continues it exactly.
        """
        metrics: dict[str, float] = {}
        total = self.config.total_steps
        if resume:
            self.load()
            self.resumed_finished = self.num_updates >= total
            if self.resumed_finished:
                key = "train.steps" if self.config.steps is not None else "train.epochs"
                say_finished(self.output_dir, self.num_updates, "updates", key, total)
                return metrics
            trim_csv_scalars(self.logger, self.num_updates)
        bar = tqdm(
            total=total,
            initial=self.num_updates,
            desc="train",
            disable=not (self.config.progress and self.ranks.main),
        )
        since, logged_at = time.perf_counter(), self.num_updates
        with bar, StopOnSignal(on_request=notice_stop) as stop:
            while self.num_updates < total:
                metrics = self.update()
                bar.update(1)
                if self.num_updates % self.config.log_every == 0:
                    now = time.perf_counter()
                    metrics["update_s"] = (now - since) / (self.num_updates - logged_at)
                    since, logged_at = now, self.num_updates
                    self._log(metrics)
                    losses = {k: v for k, v in metrics.items() if k.startswith("loss_")}
                    bar.set_postfix({k: f"{v:.3g}" for k, v in host_scalars(losses).items()})
                if self.num_updates % self.config.checkpoint_every == 0:
                    self.save()
                if any_rank(stop.requested, self.ranks):
                    self._stop(stop.signal_name or "SIGTERM")
        if self._saved_at != self.num_updates:
            self.save()
        return host_scalars(metrics)

    def end_distributed(self) -> bool:
        """After training: end the process group of several ranks. Rank 0 goes on alone (its
        later saves write without the others), so what follows training runs once.

        Returns:
            Whether this process goes on: rank 0 (or the one process) True, the others False.
        """
        main = self.ranks.main
        if self.ranks.distributed:  # rank 0's later saves keep the others' last RNG states
            self._left_rng = self._rank_rng[1:]
        leave_distributed(self.ranks)
        self.ranks = SINGLE
        return main

    def _stop(self, signal_name: str) -> None:
        """Save (unless this update is saved), say where the run stopped and raise
        ``RunStopped``."""
        path = (
            self.save() if self._saved_at != self.num_updates else find_checkpoint(self.output_dir)
        )
        stopped = RunStopped(signal_name, self.num_updates, "updates", path)
        sys.stderr.write(f"{stopped}\n")
        raise stopped

    def _log(self, metrics: dict[str, torch.Tensor | float]) -> None:
        metrics = host_scalars(metrics)
        self.history.append({"update": self.num_updates, **metrics})
        if self.logger is not None:
            for key, value in metrics.items():
                self.logger.log_scalar(f"train/{key}", value, step=self.num_updates)

    def state_dict(self) -> dict[str, Any]:
        return {
            "history": self.history,
            "scheduler": self.scheduler.state_dict(),
            "rank_rng": torch.stack(self._rank_rng or [torch.get_rng_state()]),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.history = list(state["history"])
        self._scheduler_state = state.get("scheduler")
        self._rank_rng = list(state["rank_rng"]) if "rank_rng" in state else []

    def save(self) -> Path:
        """Checkpoint now (also after ``run``: e.g. recomputed BatchNorm statistics).

        Returns:
            The checkpoint's folder.

        Under several ranks every rank calls it at the same update (it gathers their RNG
        states); rank 0 writes, the others wait for it and return the same folder.

        Raises:
            NonFiniteStateError: if a weight or moment is NaN or inf (nothing is written).
        """
        self.updater.check_finite()
        self._rank_rng = gather_rng_states(self.ranks) + self._left_rng
        if self.ranks.main:
            path = self.checkpoints.save(self.num_updates)
        if self.ranks.distributed:
            dist.barrier(group=self.ranks.wait_group)
        if not self.ranks.main:
            path = find_checkpoint(self.output_dir)
        self._saved_at = self.num_updates
        return path

    def load(self) -> None:
        """Restore the newest checkpoint.

        One written before the scheduler was saved (its lr a function of the update count)
        gets the scheduler stepped up to its update count. The optimiser settings that the
        config changed since win (``Updater.resume_notes``, each said on stderr); each group's
        lr is its (maybe new) base lr x the schedule's factor at the restored position, as the
        scheduler would have set it (the checkpoint's own value if nothing changed).
        """
        self.checkpoints.load()
        if self._scheduler_state is not None:
            self.scheduler.load_state_dict(self._scheduler_state)
        else:
            with warnings.catch_warnings():  # no optimiser step yet in this process
                warnings.filterwarnings("ignore", message="Detected call of `lr_scheduler.step")
                for _ in range(self._schedule_position(self.num_updates)):
                    self.scheduler.step()
        position, groups = self.scheduler.last_epoch, self.optimizer.param_groups
        self.scheduler.base_lrs = [group["initial_lr"] for group in groups]
        for group, factor in zip(groups, self.scheduler.lr_lambdas, strict=True):
            group["lr"] = group["initial_lr"] * factor(position)
        if self._rank_rng:  # after the checkpoint's own (rank 0's) RNG state
            restore_rank_rng(self._rank_rng, self.ranks)
        if self.ranks.main:
            for note in self.updater.resume_notes:
                sys.stderr.write(f"{note}\n")
        self._saved_at = self.num_updates


def recalibrate_batchnorm(module: nn.Module, frames: torch.Tensor, batch_size: int = 256) -> int:
    """Recompute every BatchNorm's running statistics of ``module`` over ``frames``.

    The exact average over ``frames`` (``torch.optim.swa_utils.update_bn`` over
    ``batch_size`` chunks: train mode, no gradients), then it is left in eval mode.
    Running averages with momentum lag behind an encoder that is still changing fast, and
    eval-mode embeddings then drift away from the training-mode ones the predictor learnt
    on (seen on TwoRoom: latent norm 65 in eval vs 8 in training); an exact pass fixes it.

    Args:
        module: the module whose BatchNorm layers are recalibrated.
        frames: the frames to average over.
        batch_size: the size of the chunks ``frames`` is split into.

    Returns:
        The number of BatchNorm layers.
    """
    update_bn(frames.split(batch_size), module)
    module.eval()
    return sum(isinstance(m, nn.modules.batchnorm._BatchNorm) for m in module.modules())
