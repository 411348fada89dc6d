"""One latent MPC planner, the cost modules it scores trajectories with and the proposals it
draws candidates from."""

from tcwm_rl.planners.costs import GoalLatentCost, RewardValueCost, UncertaintyPenalty
from tcwm_rl.planners.mpc import SCHEDULES, LatentMPC, MPCConfig
from tcwm_rl.planners.policy import PolicyPriorActor
from tcwm_rl.planners.proposals import GaussianProposal
from tcwm_rl.planners.schedules import LinearSchedule, PlannerSchedule

__all__ = [
    "SCHEDULES",
    "GaussianProposal",
    "GoalLatentCost",
    "LatentMPC",
    "LinearSchedule",
    "MPCConfig",
    "PlannerSchedule",
    "PolicyPriorActor",
    "RewardValueCost",
    "UncertaintyPenalty",
]
