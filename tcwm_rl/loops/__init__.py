"""Training loops, evaluation, checkpoints and logging."""

from tcwm_rl.loops.checkpoint import RunCheckpoint, load_optimizer_state
from tcwm_rl.loops.evaluation import EvalResult, evaluate, write_video
from tcwm_rl.loops.goal_eval import (
    GoalEvalResult,
    GoalTask,
    RandomBlockPolicy,
    evaluate_goal_reaching,
    run_goal_evaluation,
    sample_dataset_tasks,
    sample_goal_tasks,
)
from tcwm_rl.loops.logging import LOGGER_BACKENDS, make_logger, trim_csv_scalars
from tcwm_rl.loops.offline import OfflineLoop, OfflineLoopConfig, recalibrate_batchnorm
from tcwm_rl.loops.online import OnlineLoop, OnlineLoopConfig
from tcwm_rl.loops.plot import plot_goal_eval, plot_learning_curve
from tcwm_rl.loops.stopping import RunStopped
from tcwm_rl.loops.updater import (
    NonFiniteLossError,
    StaleOptimizerError,
    TDMPCUpdater,
    Updater,
    loss_terms,
)

# Reading checkpoints lives in tcwm_rl.utils (models read them too); the recipes and tests
# import it from here.
from tcwm_rl.utils import CheckpointError, check_checkpoint, find_checkpoint, load_checkpoint

__all__ = [
    "LOGGER_BACKENDS",
    "CheckpointError",
    "EvalResult",
    "GoalEvalResult",
    "GoalTask",
    "NonFiniteLossError",
    "StaleOptimizerError",
    "OfflineLoop",
    "OfflineLoopConfig",
    "OnlineLoop",
    "OnlineLoopConfig",
    "RandomBlockPolicy",
    "RunCheckpoint",
    "RunStopped",
    "TDMPCUpdater",
    "Updater",
    "check_checkpoint",
    "evaluate",
    "evaluate_goal_reaching",
    "find_checkpoint",
    "load_checkpoint",
    "load_optimizer_state",
    "loss_terms",
    "make_logger",
    "trim_csv_scalars",
    "plot_goal_eval",
    "plot_learning_curve",
    "recalibrate_batchnorm",
    "run_goal_evaluation",
    "sample_dataset_tasks",
    "sample_goal_tasks",
    "write_video",
]
