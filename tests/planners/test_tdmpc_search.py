"""TD-MPC's planner settings: std and horizon schedules, MPPI momentum, the policy mixture."""

import pytest
import torch
from tensordict import TensorDict

from tcwm_rl.models import TDMPCModelSize, make_told_world_model
from tcwm_rl.planners import LatentMPC, LinearSchedule, PlannerSchedule, RewardValueCost

SIZE = TDMPCModelSize(latent_dim=8, enc_dim=16, mlp_dim=16, num_q=2, num_bins=0)


def told_model(obs_dim: int = 3, action_dim: int = 2):
    return make_told_world_model([obs_dim], action_dim, SIZE)


def told_planner(wm, **settings) -> LatentMPC:
    """TD-MPC's planner (min of both Q-nets) over ``wm``, at a tiny search size."""
    return LatentMPC(wm, RewardValueCost(wm, 0.99, "min"), 2, num_elites=4, **settings)


@pytest.mark.parametrize(
    "step, value", [(0, 0.5), (12_500, 0.275), (25_000, 0.05), (100_000, 0.05), (-5, 0.5)]
)
def test_linear_schedule_start_mid_end(step, value):
    assert LinearSchedule(0.5, 0.05, 25_000)(step) == pytest.approx(value)


def test_planner_schedule_sets_min_std_and_an_integer_horizon():
    wm = told_model()
    planner = told_planner(wm, horizon=5, num_samples=32, iterations=2, num_policy_samples=4)
    schedule = PlannerSchedule(
        LinearSchedule(0.5, 0.05, 25_000), LinearSchedule(1, 5, 25_000), max_horizon=5
    )
    for step, (horizon, std) in {0: (1, 0.5), 12_500: (3, 0.275), 25_000: (5, 0.05)}.items():
        schedule(planner, step)
        assert planner.config.horizon == horizon and planner.config.min_std == pytest.approx(std)
    # a plan at the scheduled horizon warm-starts a mean of that length
    schedule(planner, 6_250)  # int(1 + 4 x 0.25) = 2
    td = TensorDict({"observation": torch.randn(1, 3)}, [1])
    planner(td)
    assert planner.warm_start_mean.shape == (1, 2, 2)
    schedule(planner, 12_500)
    assert planner.warm_start_mean.shape[0] == 0  # a new horizon drops the old warm start
    with pytest.raises(ValueError, match="max_horizon"):
        PlannerSchedule(horizon=LinearSchedule(1, 5, 10))


def _one_iteration_mean(momentum: float, seed: int = 0) -> torch.Tensor:
    torch.manual_seed(seed)
    wm = told_model()
    for p in wm.reward.parameters():  # a reward that prefers positive first actions
        torch.nn.init.normal_(p, std=0.5)
    planner = told_planner(
        wm, horizon=2, num_samples=64, iterations=1, num_policy_samples=0, momentum=momentum
    )
    torch.manual_seed(seed)
    td = TensorDict({"observation": torch.randn(1, 3)}, [1])
    planner(td)
    return planner.warm_start_mean


def test_momentum_keeps_that_share_of_the_last_mean():
    # one iteration from a zero mean: the refit mean is (1 - momentum) x the elites' mean
    plain, kept = _one_iteration_mean(0.0), _one_iteration_mean(0.25)
    assert torch.allclose(kept, 0.75 * plain, atol=1e-6)
    assert plain.abs().max() > 1e-3
    with pytest.raises(ValueError, match="momentum"):
        LatentMPC(told_model(), RewardValueCost(told_model()), 2, momentum=1.0)


def test_policy_mixture_candidates_are_the_policy_rollout():
    wm = told_model()
    planner = told_planner(wm, horizon=3, num_samples=30, iterations=1, num_policy_samples=5)
    z = torch.randn(1, 8)
    torch.manual_seed(1)
    actions = planner._policy_rollouts(z)  # [1, 5, 3, 2]
    torch.manual_seed(1)
    latent, expected = z.expand(5, 8), []
    for _ in range(3):
        expected.append(wm.policy_action(latent))
        latent = wm.next_latent(latent, expected[-1])
    assert actions.shape == (1, 5, 3, 2)
    assert torch.allclose(actions[0], torch.stack(expected, 1))
    noise = actions[0, :, 0] - wm.policy.module(z, True)[1]  # the first step's noise
    assert 0 < noise.abs().max() <= 0.3 + 1e-6  # TOLD's clipped noise around its mean


def test_terminal_value_min_or_avg_of_the_two_q_nets():
    wm = told_model()
    for p in wm.value.parameters():
        torch.nn.init.normal_(p, std=0.3)
    latents, actions = torch.randn(4, 3, 8), torch.rand(4, 2, 2) * 2 - 1
    td = TensorDict({"latent": latents, "action": actions}, [4])
    torch.manual_seed(0)
    low = RewardValueCost(wm, 0.9, "min")(td.clone())["cost"]
    torch.manual_seed(0)
    mean = RewardValueCost(wm, 0.9, "avg")(td.clone())["cost"]
    assert (low >= mean - 1e-6).all() and (low > mean + 1e-6).any()  # cost = -value
    with pytest.raises(ValueError, match="q_reduction"):
        RewardValueCost(wm, 0.9, "max")
