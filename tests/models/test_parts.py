"""A world-model part is swapped from the command line (``model.parts.<part>._target_``) or from
Python (``build_updater(..., encoder=module)``) without copying the recipe, and the swapped
module is the one that trains."""

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn

from tcwm_rl.models import TDMPCModelSize, make_tdmpc_world_model
from tcwm_rl.modules import SimNorm, StateEncoder
from tcwm_rl.planners import GaussianProposal, GoalLatentCost
from tcwm_rl.recipes.config import ConfigError, build_proposal, compose_config
from tcwm_rl.recipes.goal import block_dim, build_goal_planner, build_world_model, prepare_dataset
from tcwm_rl.recipes.tdmpc import build_updater

TINY = ["model.latent_dim=16", "model.enc_dim=16", "model.mlp_dim=16", "model.num_bins=21"]


class WideEncoder(nn.Module):
    """A user's encoder: the recipe calls it with ``obs_shape`` and ``size`` plus its keys."""

    def __init__(self, obs_shape: list[int], size: TDMPCModelSize, width: int = 32) -> None:
        super().__init__()
        self.width = width
        self.net = nn.Sequential(
            nn.Linear(obs_shape[0], width), nn.ELU(), nn.Linear(width, size.latent_dim)
        )
        self.norm = SimNorm(size.simnorm_group)

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        return self.norm(self.net(observation))


def trains(updater, module: nn.Module, slice_batch) -> bool:
    before = [p.detach().clone() for p in module.parameters()]
    updater.step(slice_batch)
    return all(not torch.equal(b, p) for b, p in zip(before, module.parameters(), strict=True))


def test_a_config_target_swaps_the_encoder_and_it_trains(slice_batch):
    target = f"{__name__}.WideEncoder"
    cfg = compose_config(
        "tdmpc",
        overrides=[
            *TINY,
            f"model.parts.encoder._target_={target}",
            "+model.parts.encoder.width=24",
        ],
    )
    updater = build_updater(cfg, [5], 2, discount=0.9)
    encoder = updater.loss.world_model.encoder.module
    assert isinstance(encoder, WideEncoder) and encoder.width == 24
    assert trains(updater, encoder, slice_batch)


def test_a_module_given_in_python_wins_over_the_config(slice_batch):
    cfg = compose_config("tdmpc", overrides=TINY)
    size = TDMPCModelSize(latent_dim=16, enc_dim=16, mlp_dim=16)
    mine = TensorDictModule(WideEncoder([5], size, width=8), ["observation"], ["latent"])
    updater = build_updater(cfg, [5], 2, discount=0.9, encoder=mine)
    assert updater.loss.world_model.encoder is mine
    assert trains(updater, mine, slice_batch)
    default = build_updater(cfg, [5], 2, discount=0.9).loss.world_model.encoder.module
    assert isinstance(default, StateEncoder)  # TD-MPC2's when nothing is swapped


def test_an_unknown_part_or_a_non_module_is_named(tiny_size):
    with pytest.raises(TypeError, match="unknown part.*'proprio_head'"):
        make_tdmpc_world_model("observation", [5], 2, tiny_size, proprio_head=nn.Identity())
    with pytest.raises(TypeError, match="encoder must be an nn.Module"):
        make_tdmpc_world_model("observation", [5], 2, tiny_size, encoder=lambda x: x)


class ScaledGoalCost(GoalLatentCost):
    """A user's goal cost: the package's, times a constant (the recipe passes its keys)."""

    def __init__(self, scale: float = 1.0, **kwargs) -> None:
        super().__init__(**kwargs)
        self.scale = scale

    def forward(self, td):
        td = super().forward(td)
        td.set("cost", self.scale * td["cost"])
        return td


class MeanPredictor(nn.Module):
    """A user's LeWM predictor: next latent = the window's latents plus a learnt action map."""

    def __init__(self, action_dim: int, size) -> None:
        super().__init__()
        self.action = nn.Linear(action_dim, size.latent_dim)

    def forward(self, latent: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return latent + self.action(action)


class ZeroProposal(GaussianProposal):
    """A user's candidate proposal: the package's Gaussian, with the first ``zeros`` candidates
    all-zero sequences (counted per call)."""

    def __init__(self, zeros: int = 1) -> None:
        super().__init__()
        self.zeros, self.calls = zeros, 0

    def forward(self, mean, std, num, schedule):
        self.calls += 1
        candidates = super().forward(mean, std, num, schedule)
        candidates[:, : self.zeros] = 0.0
        return candidates


def test_the_planners_proposal_comes_from_the_config(tmp_path, lewm_tiny, tdmpc_tiny):
    cfg = compose_config(
        "lewm",
        overrides=[
            *lewm_tiny,
            f"dataset.path={tmp_path / 'data'}",
            f"proposal._target_={__name__}.ZeroProposal",
            "+proposal.zeros=2",
            "planner.iterations=3",
        ],
    )
    dataset = prepare_dataset(cfg)
    planner = build_goal_planner(cfg, build_world_model(cfg, dataset), block_dim(dataset))
    assert isinstance(planner.proposal, ZeroProposal) and planner.proposal.zeros == 2
    rows = dataset.steps[:2]
    planner(TensorDict({"pixels": rows["pixels"], "goal_pixels": rows["pixels"]}, [2]))
    assert planner.proposal.calls == 3  # one draw per search iteration
    online = compose_config(
        "tdmpc", overrides=[*tdmpc_tiny, f"proposal._target_={__name__}.ZeroProposal"]
    )
    assert isinstance(build_proposal(online), ZeroProposal)


def test_lewm_parts_and_the_goal_cost_come_from_the_config(tmp_path, lewm_tiny):
    overrides = [
        *lewm_tiny,
        f"dataset.path={tmp_path / 'data'}",
        f"model.parts.predictor._target_={__name__}.MeanPredictor",
        f"cost._target_={__name__}.ScaledGoalCost",
        "+cost.scale=3.0",
    ]
    cfg = compose_config("lewm", overrides=overrides)
    dataset = prepare_dataset(cfg)
    world_model = build_world_model(cfg, dataset)
    assert isinstance(world_model.dynamics.module, MeanPredictor)
    planner = build_goal_planner(cfg, world_model, block_dim(dataset))
    assert isinstance(planner.cost, ScaledGoalCost) and planner.cost.scale == 3.0
    assert planner.cost.every_step == cfg.cost.every_step  # the config's other keys reach it
    mine = nn.Linear(1, 1)
    with pytest.raises(TypeError, match="unknown part.*'decoder'"):
        build_world_model(cfg, dataset, decoder=mine)  # LeWM has no decoder


def test_tcwm_parts_swap_from_python_and_an_unknown_config_part_is_named(tmp_path, tcwm_tiny):
    cfg = compose_config("tcwm", overrides=[*tcwm_tiny, f"dataset.path={tmp_path / 'data'}"])
    dataset = prepare_dataset(cfg)
    head = nn.Linear(cfg.model.latent_dim, dataset.steps["proprio"].shape[-1])
    world_model = build_world_model(cfg, dataset, proprio_head=head)
    assert world_model.proprio_head.module is head
    bad = compose_config("tcwm", overrides=[*tcwm_tiny, "+model.parts.reward._target_=x.Y"])
    with pytest.raises(ConfigError, match="model.parts.reward: this recipe has no such part"):
        build_world_model(bad, dataset)
