"""CEM against stable-worldmodel 0.1.1's ``CEMSolver`` (LeWM's planner; skipped when the
reference is not installed): with its settings (``REFERENCE_CEM``) and the same seed, our
``LatentMPC`` draws the same candidates and ends at the same mean action sequence."""

from types import SimpleNamespace

import torch
from gymnasium.spaces import Box
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictModuleBase
from torch import nn

from tcwm_rl.models.world_model import LatentWorldModel
from tcwm_rl.planners import LatentMPC

REFERENCE_CEM = dict(  # CEMSolver's defaults and behaviour (stable_worldmodel/solver/cem.py)
    schedule="cem",
    num_samples=300,
    num_elites=30,
    iterations=30,
    max_std=1.0,  # var_scale: the initial std
    num_policy_samples=0,
    mean_candidate=True,
    unbiased_std=True,
    clamp_std=False,
    clamp_actions=False,
)
TARGET = torch.tensor([0.3, -0.7, 1.4, 0.1])  # one block of 2 env actions x 2 dims


class Still(nn.Module):
    def forward(self, latent: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return latent


class QuadraticCost(TensorDictModuleBase):
    """``||actions - TARGET||^2`` over the horizon, in our cost interface and the reference's
    ``Costable.get_cost``."""

    in_keys, out_keys = ["action"], ["cost"]

    def forward(self, td):
        td.set("cost", self.get_cost(None, td.get("action")))
        return td

    def get_cost(self, info, candidates):
        return (candidates - TARGET).pow(2).sum((-1, -2))


def test_cem_plan_matches_the_reference_solver(reference_cem_solver):
    envs, horizon, seed = 3, 5, 1234
    cost = QuadraticCost()
    reference = reference_cem_solver(cost, batch_size=envs, var_scale=1.0, device="cpu", seed=seed)
    reference.configure(
        action_space=Box(-1.0, 1.0, shape=(envs, 2)),
        n_envs=envs,
        config=SimpleNamespace(horizon=horizon, action_block=2),
    )
    theirs = reference.solve({"state": torch.zeros(envs, 1)})["actions"]  # [envs, H, 4]
    world_model = LatentWorldModel(
        encoder=TensorDictModule(nn.Identity(), ["observation"], ["latent"]),
        dynamics=TensorDictModule(Still(), ["latent", "action"], [("next", "latent")]),
    )
    planner = LatentMPC(world_model, cost, 4, horizon=horizon, **REFERENCE_CEM)
    torch.manual_seed(seed)  # the reference's own generator, seeded alike, draws the same
    action = planner(TensorDict({"observation": torch.zeros(envs, 1)}, [envs]))["action"]
    torch.testing.assert_close(planner.warm_start_mean, theirs, atol=1e-5, rtol=0)
    torch.testing.assert_close(action, theirs[:, 0], atol=1e-5, rtol=0)
    assert (theirs - TARGET).abs().max() < 0.05  # both found the optimum
