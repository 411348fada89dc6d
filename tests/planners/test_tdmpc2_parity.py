"""The MPPI planner against the official TD-MPC2's (fixtures/tdmpc2_reference/): from the same
weights and seed it picks the same action and keeps the same warm-start mean.

Ours draws what the reference's ``TDMPC2._plan`` draws, in the same order and shapes: the
policy rollouts first (its candidates come first), each iteration's sampling noise
time-major, the terminal ``pi`` and ``randperm`` of the value, then the Gumbel draw of the
final elite and (exploring) the action noise. The "perturbed" weights are used: there the
elite scores are separated by at least 3.5e-5 (at "init" every value is 0 and "after_update"
has near-ties, see the fixture README)."""

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type

from tcwm_rl.convert import from_tdmpc2
from tcwm_rl.planners import LatentMPC, RewardValueCost

# the reference config's planner (fixture README, "Config")
REFERENCE_PLANNER = dict(
    horizon=3,
    num_samples=512,
    num_elites=64,
    iterations=6,
    num_policy_samples=24,
    temperature=0.5,
    min_std=0.05,
    max_std=2.0,
    eval_action="sample",
    nan_cost=0.0,
)


@pytest.mark.parametrize("variant,dropout", [("q2", 0.0), ("q5", 0.01)])
def test_plan_matches_the_reference(tdmpc2_reference, variant, dropout):
    fx = tdmpc2_reference(variant)
    wm = from_tdmpc2(fx["perturbed"]["state_dict"], q_dropout=dropout).eval()
    planner = LatentMPC(wm, RewardValueCost(wm, fx["discount"]), 1, **REFERENCE_PLANNER)
    obs, ref = fx["inputs"]["obs"], fx["perturbed"]["plan"]
    steps = (
        ("t0_eval", 0, "plan_t0", ExplorationType.DETERMINISTIC),  # t0: no warm start
        ("next_explore", 1, "plan_next", ExplorationType.RANDOM),  # warm-started, with noise
    )
    for name, row, seed, exploration in steps:
        torch.manual_seed(fx["seeds"][seed])
        with set_exploration_type(exploration):
            action = planner(TensorDict({"observation": obs[row : row + 1]}, [1]))["action"]
        torch.testing.assert_close(action[0], ref[name]["action"], atol=1e-5, rtol=0)
        torch.testing.assert_close(
            planner.warm_start_mean[0], ref[name]["prev_mean_after"], atol=1e-5, rtol=0
        )
