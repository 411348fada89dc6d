"""Training loops, evaluation, checkpoints and logging."""

from tcwm_rl.loops.checkpoint import (
    CheckpointError,
    capture_rng,
    load_checkpoint,
    restore_rng,
    save_checkpoint,
)
from tcwm_rl.loops.evaluation import EvalResult, evaluate, write_video
from tcwm_rl.loops.logging import LOGGER_BACKENDS, make_logger
from tcwm_rl.loops.online import OnlineLoop, OnlineLoopConfig
from tcwm_rl.loops.plot import plot_learning_curve
from tcwm_rl.loops.updater import NonFiniteLossError, TDMPCUpdater

__all__ = [
    "LOGGER_BACKENDS",
    "CheckpointError",
    "EvalResult",
    "NonFiniteLossError",
    "OnlineLoop",
    "OnlineLoopConfig",
    "TDMPCUpdater",
    "capture_rng",
    "evaluate",
    "load_checkpoint",
    "make_logger",
    "plot_learning_curve",
    "restore_rng",
    "save_checkpoint",
    "write_video",
]
