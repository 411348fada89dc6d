"""State dicts of the reference implementations into (and out of) ``tcwm_rl`` models:
TD-MPC's (``tdmpc``), TD-MPC2's (``tdmpc2``) and LeWorldModel's (``lewm``)."""

from tcwm_rl.convert.common import CheckpointMismatchError, load_tensor_file
from tcwm_rl.convert.lewm import from_lewm, lewm_model_size, load_lewm_checkpoint
from tcwm_rl.convert.tdmpc import (
    from_tdmpc,
    load_tdmpc_checkpoint,
    make_told_world_model,
    tdmpc_model_size,
    tdmpc_target,
    to_tdmpc,
)
from tcwm_rl.convert.tdmpc2 import (
    from_tdmpc2,
    load_tdmpc2_state_dict,
    tdmpc2_current_layout,
    tdmpc2_model_size,
    tdmpc2_num_tasks,
    tdmpc2_target_q,
    to_tdmpc2,
)
from tcwm_rl.convert.tdmpc2_tasks import TASK_SETS, UnknownTaskError, multitask_checkpoint

__all__ = [
    "TASK_SETS",
    "CheckpointMismatchError",
    "UnknownTaskError",
    "from_lewm",
    "from_tdmpc",
    "from_tdmpc2",
    "lewm_model_size",
    "load_lewm_checkpoint",
    "load_tdmpc_checkpoint",
    "load_tdmpc2_state_dict",
    "load_tensor_file",
    "make_told_world_model",
    "multitask_checkpoint",
    "tdmpc_model_size",
    "tdmpc_target",
    "tdmpc2_current_layout",
    "tdmpc2_model_size",
    "tdmpc2_num_tasks",
    "tdmpc2_target_q",
    "to_tdmpc",
    "to_tdmpc2",
]
