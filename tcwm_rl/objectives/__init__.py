"""TorchRL LossModules of the recipes."""

from tcwm_rl.objectives.jepa import JEPALoss
from tcwm_rl.objectives.running_scale import RunningScale
from tcwm_rl.objectives.sigreg import SIGReg
from tcwm_rl.objectives.tcwm import TCWMLoss, info_nce
from tcwm_rl.objectives.tdmpc import TDMPCLoss

__all__ = ["JEPALoss", "RunningScale", "SIGReg", "TCWMLoss", "TDMPCLoss", "info_nce"]
