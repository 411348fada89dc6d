"""One latent MPC planner and the cost modules it scores trajectories with."""

from tcwm_rl.planners.costs import GoalLatentCost, RewardValueCost
from tcwm_rl.planners.mpc import SCHEDULES, LatentMPC, MPCConfig

__all__ = ["SCHEDULES", "GoalLatentCost", "LatentMPC", "MPCConfig", "RewardValueCost"]
