"""World models (TD-MPC2's and TD-MPC's, LeWM's, TC-WM's): a container of TensorDictModules with encode / step / rollout; the frozen
encoder registry (its ``lewm`` backend reads a LeWM run's world model)."""

from tcwm_rl.models.frozen_encoders import FROZEN_BACKENDS, make_frozen_encoder
from tcwm_rl.models.lewm import LeWMModelSize, make_lewm_world_model, make_window_predictor
from tcwm_rl.models.tcwm import TCWMModelSize, make_tcwm_world_model
from tcwm_rl.models.tdmpc import TDMPCModelSize, make_tdmpc_world_model
from tcwm_rl.models.told import make_told_world_model
from tcwm_rl.models.world_model import LatentWorldModel, reduce_q

__all__ = [
    "FROZEN_BACKENDS",
    "LatentWorldModel",
    "LeWMModelSize",
    "TCWMModelSize",
    "TDMPCModelSize",
    "make_frozen_encoder",
    "make_lewm_world_model",
    "make_tcwm_world_model",
    "make_tdmpc_world_model",
    "make_told_world_model",
    "make_window_predictor",
    "reduce_q",
]
