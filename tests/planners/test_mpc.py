import pytest
import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictModuleBase
from torch import nn
from torchrl.envs.utils import ExplorationType, set_exploration_type

from tcwm_rl.models import LatentWorldModel
from tcwm_rl.models.tdmpc import make_tdmpc_world_model
from tcwm_rl.planners import GoalLatentCost, LatentMPC, MPCConfig, RewardValueCost


class Integrator(nn.Module):
    """z' = z + a: a latent model whose optimum is known in closed form."""

    def forward(self, latent: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return latent + action


def integrator_model() -> LatentWorldModel:
    return LatentWorldModel(
        encoder=TensorDictModule(nn.Identity(), in_keys=["observation"], out_keys=["latent"]),
        dynamics=TensorDictModule(
            Integrator(), in_keys=["latent", "action"], out_keys=[("next", "latent")]
        ),
    )


class ActionQuadraticCost(TensorDictModuleBase):
    """cost = sum_t ||a_t - target_t||^2, minimised by actions == target."""

    in_keys = ["action"]
    out_keys = ["cost"]

    def __init__(self, target: torch.Tensor) -> None:
        super().__init__()
        self.target = target

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        td.set("cost", (td.get("action") - self.target).pow(2).sum((-1, -2)))
        return td


TARGET = torch.tensor([[0.5, -0.3], [0.2, 0.7], [-0.6, 0.1]])


@pytest.mark.parametrize(
    ("schedule", "eval_action"),
    [("mppi", "best"), ("mppi", "sample"), ("mppi", "mean"), ("cem", "best")],
)
def test_planner_finds_the_optimum_of_a_quadratic_cost(schedule, eval_action):
    torch.manual_seed(0)
    planner = LatentMPC(
        integrator_model(),
        ActionQuadraticCost(TARGET),
        action_dim=2,
        horizon=3,
        num_samples=512,
        num_elites=32,
        iterations=8,
        temperature=0.5,
        min_std=0.01,
        num_policy_samples=0,
        schedule=schedule,
        eval_action=eval_action,
    )
    td = TensorDict({"observation": torch.zeros(4, 2)}, batch_size=[4])
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        planner(td)
    assert td["action"].shape == (4, 2)
    assert torch.allclose(td["action"], TARGET[0].expand(4, 2), atol=0.06)
    assert torch.allclose(planner.warm_start_mean, TARGET.expand(4, 3, 2), atol=0.06)
    if schedule == "cem" or eval_action == "mean":  # the refit mean's first action
        assert torch.equal(td["action"], planner.warm_start_mean[:, 0])


class FirstCandidates(ActionQuadraticCost):
    """The quadratic cost, keeping each call's candidate 0 (``action [B, T, A]``): with
    ``mean_candidate`` the mean a CEM iteration starts from."""

    def __init__(self, target: torch.Tensor) -> None:
        super().__init__(target)
        self.seen: list[torch.Tensor] = []

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        self.seen.append(td.get("action")[:, 0].clone())
        return super().forward(td)


def first_candidate_planner(**settings) -> LatentMPC:
    """One CEM iteration per plan whose candidate 0 is the mean it starts from."""
    return LatentMPC(
        integrator_model(),
        FirstCandidates(TARGET),
        action_dim=2,
        horizon=3,
        num_samples=16,
        num_elites=4,
        iterations=1,
        num_policy_samples=0,
        schedule="cem",
        mean_candidate=True,
        **settings,
    )


def plan(planner: LatentMPC, is_init: list[bool] | None = None) -> torch.Tensor:
    """One plan for two envs; the mean it started from."""
    td = TensorDict({"observation": torch.zeros(2, 2)}, batch_size=[2])
    if is_init is not None:
        td["is_init"] = torch.tensor(is_init).unsqueeze(-1)
    planner(td)
    return planner.cost.seen[-1]


def shifted(mean: torch.Tensor) -> torch.Tensor:
    """``mean [B, T, A]`` one step on: the warm start after executing its first action."""
    return torch.cat([mean[:, 1:], torch.zeros_like(mean[:, :1])], 1)


def test_warm_start_shifts_the_previous_mean_and_resets_on_is_init():
    torch.manual_seed(0)
    planner = first_candidate_planner()
    assert planner.warm_start_mean.shape == (0, 3, 2)  # nothing planned yet
    assert torch.equal(plan(planner), torch.zeros(2, 3, 2))
    first = planner.warm_start_mean.clone()
    assert first.abs().sum() > 0
    assert torch.equal(plan(planner), shifted(first))
    second = planner.warm_start_mean.clone()
    start = plan(planner, is_init=[True, False])  # env 0 starts a new episode
    assert torch.equal(start[0], torch.zeros(3, 2)) and torch.equal(start[1], shifted(second)[1])
    planner.reset()
    assert planner.warm_start_mean.shape == (0, 3, 2)
    assert torch.equal(plan(planner), torch.zeros(2, 3, 2))


def test_no_warm_start_starts_from_zero_every_call():
    torch.manual_seed(0)
    planner = first_candidate_planner(warm_start=False)
    for _ in range(3):
        assert torch.equal(plan(planner), torch.zeros(2, 3, 2))
    assert planner.warm_start_mean.abs().sum() > 0  # the plans moved; the next starts at 0


def test_cem_with_goal_latent_cost_reaches_goals_for_a_batch_of_envs():
    torch.manual_seed(0)
    planner = LatentMPC(
        integrator_model(),
        GoalLatentCost("goal_latent", every_step=True),
        action_dim=2,
        horizon=3,
        num_samples=256,
        num_elites=16,
        iterations=6,
        min_std=0.01,
        num_policy_samples=0,
        schedule="cem",
        context_keys=("goal_latent",),
    )
    goal = torch.tensor([[1.5, -0.8], [-2.0, 0.4], [0.3, 0.3]])
    state = torch.zeros(3, 2)
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        for _ in range(5):  # receding horizon in the true (integrator) system
            td = TensorDict({"observation": state, "goal_latent": goal}, batch_size=[3])
            state = state + planner(td)["action"]
    assert (state - goal).norm(dim=-1).max() < 0.05


def test_mppi_subtracts_the_max_so_huge_returns_do_not_give_nan():
    class HugeCost(ActionQuadraticCost):
        def forward(self, td):
            super().forward(td)
            td.set("cost", td.get("cost") * 1e6 - 1e9)
            return td

    planner = LatentMPC(
        integrator_model(),
        HugeCost(TARGET),
        action_dim=2,
        horizon=3,
        num_samples=64,
        num_elites=8,
        iterations=3,
        num_policy_samples=0,
    )
    action = planner(TensorDict({"observation": torch.zeros(2)}, batch_size=[]))["action"]
    assert action.shape == (2,) and torch.isfinite(action).all()


def test_reward_value_cost_and_policy_samples_on_a_tdmpc_model(tiny_wm):
    planner = LatentMPC(
        tiny_wm,
        RewardValueCost(tiny_wm, 0.99),
        action_dim=2,
        horizon=3,
        num_samples=32,
        num_elites=8,
        iterations=2,
        num_policy_samples=4,
    )
    td = TensorDict({"observation": torch.randn(3, 5)}, batch_size=[3])
    out = planner(td)
    assert out["action"].shape == (3, 2) and out["action"].abs().le(1).all()
    latents = torch.randn(3, 7, 4, 16)
    actions = torch.rand(3, 7, 3, 2)
    cost = RewardValueCost(tiny_wm, 0.9)(TensorDict({"latent": latents, "action": actions}, [3, 7]))
    assert cost["cost"].shape == (3, 7)
    # minus (the discounted rewards of every step + the discounted terminal Q); the same seed
    # gives the same policy noise and the same two drawn members at the terminal latent
    with torch.no_grad():  # the heads start at zero: give them weights
        for param in [*tiny_wm.reward.parameters(), *tiny_wm.value.parameters()]:
            param.normal_(0.0, 0.5)
    rewards = tiny_wm.predict_reward(latents[..., :-1, :], actions).squeeze(-1)
    terminal = latents[..., -1, :]
    torch.manual_seed(5)
    cost = RewardValueCost(tiny_wm, 0.9)(TensorDict({"latent": latents, "action": actions}, [3, 7]))
    torch.manual_seed(5)
    q = tiny_wm.predict_q(terminal, tiny_wm.policy_action(terminal))
    expected = (rewards * 0.9 ** torch.arange(3.0)).sum(-1) + 0.9**3 * q.squeeze(-1)
    assert rewards.abs().min() > 0 and q.abs().min() > 0
    assert torch.allclose(cost["cost"], -expected, atol=1e-5)


def test_reward_value_cost_stops_counting_after_a_predicted_end(tiny_size):
    """With a termination head a trajectory counts no reward or value after the first latent
    predicted terminal (the reference's _estimate_value)."""
    torch.manual_seed(0)
    wm = make_tdmpc_world_model("observation", [5], 2, tiny_size, episodic=True)
    with torch.no_grad():
        for param in [*wm.reward.parameters(), *wm.value.parameters()]:
            param.normal_(0.0, 0.5)
        head = wm.termination.module[-1]
        head.weight.zero_()
    latents, actions = torch.randn(4, 6, 4, 16), torch.rand(4, 6, 3, 2)
    td = TensorDict({"latent": latents, "action": actions}, [4, 6])
    rewards = wm.predict_reward(latents[..., :-1, :], actions).squeeze(-1)
    with torch.no_grad():
        head.bias.fill_(-5.0)  # never ends: the plain sum
    torch.manual_seed(5)
    alive = RewardValueCost(wm, 0.9)(td.clone())["cost"]
    with torch.no_grad():
        head.bias.fill_(5.0)  # ends at the first step: only the first reward counts
    ended = RewardValueCost(wm, 0.9)(td.clone())["cost"]
    torch.testing.assert_close(ended, -rewards[..., 0])
    assert not torch.allclose(alive, ended)


def test_planner_rejects_bad_settings(tiny_wm):
    cost = RewardValueCost(tiny_wm)
    with pytest.raises(ValueError, match="eval_action must be one of"):
        LatentMPC(tiny_wm, cost, 2, eval_action="argmax")
    with pytest.raises(ValueError, match="schedule must be one of"):
        LatentMPC(tiny_wm, cost, 2, schedule="icem-typo")
    with pytest.raises(ValueError, match="num_elites"):
        LatentMPC(tiny_wm, cost, 2, num_samples=8, num_elites=64, num_policy_samples=0)
    with pytest.raises(ValueError, match="needs a world model with a policy"):
        LatentMPC(integrator_model(), cost, 2, num_policy_samples=4)
    with pytest.raises(TypeError, match="num_sample"):
        LatentMPC(tiny_wm, cost, 2, num_sample=8)  # a misspelt setting is named
    with pytest.raises(ValueError, match="unbiased_std applies to equal elite weights"):
        LatentMPC(tiny_wm, cost, 2, unbiased_std=True)  # MPPI weights its elites
    with pytest.raises(ValueError, match="mean_candidate replaces a Gaussian candidate"):
        LatentMPC(tiny_wm, cost, 2, mean_candidate=True, num_policy_samples=4)


def test_keyword_settings_replace_single_fields_of_a_config(tiny_wm):
    config = MPCConfig(schedule="cem", num_samples=32, num_elites=4, num_policy_samples=0)
    planner = LatentMPC(tiny_wm, RewardValueCost(tiny_wm), 2, config, iterations=2)
    assert planner.config == MPCConfig(
        schedule="cem", num_samples=32, num_elites=4, num_policy_samples=0, iterations=2
    )
    assert config.iterations == 6  # the config given is left as it was
    assert LatentMPC(tiny_wm, RewardValueCost(tiny_wm), 2).config == MPCConfig()


def test_planning_runs_the_model_in_eval_mode_and_restores_it():
    seen = []

    class RecordingIntegrator(Integrator):
        def forward(self, latent, action):
            seen.append(self.training)
            return latent + action

    wm = LatentWorldModel(
        encoder=TensorDictModule(nn.Identity(), in_keys=["observation"], out_keys=["latent"]),
        dynamics=TensorDictModule(
            RecordingIntegrator(), in_keys=["latent", "action"], out_keys=[("next", "latent")]
        ),
    ).train()
    planner = LatentMPC(
        wm,
        ActionQuadraticCost(TARGET),
        action_dim=2,
        horizon=3,
        num_samples=16,
        num_elites=4,
        iterations=1,
        num_policy_samples=0,
    )
    planner(TensorDict({"observation": torch.zeros(2)}, batch_size=[]))
    assert seen and not any(seen)
    assert wm.training and wm.dynamics.module.training


def test_rollout_threads_plan_as_one_batched_rollout_and_restore_torch_threads():
    """Chunks on worker threads give the single rollout's actions (same noise) over an
    episode of a windowed LeWM model, without grad, and leave torch's thread count as it was."""
    from tcwm_rl.models import LeWMModelSize, make_lewm_world_model

    torch.manual_seed(0)
    wm = make_lewm_world_model(4, LeWMModelSize(latent_dim=16, backbone_dim=32, conv_channels=8))
    for block in wm.dynamics.module.blocks:  # AdaLN-zero starts blind to the actions
        nn.init.normal_(block.modulation[-1].weight, std=0.5)
    grad_seen = []
    wm.dynamics.module.input_proj.register_forward_pre_hook(
        lambda *_: grad_seen.append(torch.is_grad_enabled())
    )
    frames = torch.randint(0, 255, (5, 2, 3, 64, 64), dtype=torch.uint8)
    actions = {}
    threads = torch.get_num_threads()
    torch.set_num_threads(2)  # not 1, so a plan that left torch at 1 thread shows
    for workers in (1, 3):
        planner = LatentMPC(
            wm,
            GoalLatentCost(),
            action_dim=4,
            horizon=3,
            num_samples=40,
            num_elites=5,
            iterations=2,
            num_policy_samples=0,
            schedule="cem",
            goal_keys={"pixels": "goal_pixels"},
            rollout_threads=workers,
        )
        torch.manual_seed(1)
        actions[workers] = torch.stack(
            [
                planner(
                    TensorDict(
                        {
                            "pixels": frames[t],
                            "goal_pixels": frames[-1],
                            "is_init": torch.full((2, 1), t == 0),
                        },
                        [2],
                    )
                )["action"]
                for t in range(4)  # the window fills, then slides
            ]
        )
        assert torch.get_num_threads() == 2
    torch.set_num_threads(threads)
    torch.testing.assert_close(actions[3], actions[1], rtol=1e-4, atol=1e-5)
    assert grad_seen and not any(grad_seen)
    with pytest.raises(ValueError, match="rollout_threads must be >= 1"):
        LatentMPC(wm, GoalLatentCost(), 4, num_policy_samples=0, rollout_threads=0)
