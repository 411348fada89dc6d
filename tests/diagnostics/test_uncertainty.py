"""A dynamics ensemble and its calibration on known answers: identical members never disagree;
members that spread where the mean is wrong are perfectly calibrated."""

import pytest
import torch
from tensordict.nn import TensorDictModule
from torch import nn

from tcwm_rl.diagnostics import disagreement_calibration
from tcwm_rl.models import LatentWorldModel
from tcwm_rl.modules import DynamicsEnsemble
from tests.diagnostics.test_rollouts import LinearDynamics, system


class Biased(LinearDynamics):
    """The exact system plus ``c * |a|^2 * v``: wrong in proportion to the action's size."""

    def __init__(self, m, b, c: float, v: torch.Tensor) -> None:
        super().__init__(m, b)
        self.c, self.v = c, v

    def forward(self, latent, action):
        return (
            super().forward(latent, action) + self.c * action.pow(2).sum(-1, keepdim=True) * self.v
        )


def ensemble_model(members):
    encoder = TensorDictModule(nn.Identity(), in_keys=["observation"], out_keys=["latent"])
    dynamics = TensorDictModule(
        DynamicsEnsemble(members), in_keys=["latent", "action"], out_keys=[("next", "latent")]
    )
    return LatentWorldModel(encoder, dynamics)


def test_the_ensemble_means_its_members_and_trains_each_on_its_own_rows():
    m, b, latents, actions = system()
    ens = DynamicsEnsemble([LinearDynamics(m, b), LinearDynamics(2 * m, b)])
    z, a = latents[:, 0], actions[:, 0]
    each = ens.members(z, a)
    assert each.shape == (2, *z.shape)
    torch.testing.assert_close(ens.eval()(z, a), each.mean(0))
    out = ens.train()(z, a)
    assert all(any(torch.equal(out[i], each[k, i]) for k in range(2)) for i in range(len(z)))
    with pytest.raises(ValueError, match="two or more members"):
        DynamicsEnsemble([LinearDynamics(m, b)])


def test_identical_members_never_disagree_and_spread_that_tracks_error_is_calibrated():
    m, b, latents, actions = system()
    v = torch.ones(latents.shape[-1])
    same = disagreement_calibration(ensemble_model([Biased(m, b, 1.0, v)] * 2), latents, actions)
    assert all(d == 0 for d, _ in same.bins)
    spread = ensemble_model([Biased(m, b, 0.5, v), Biased(m, b, 1.5, v)])
    calibrated = disagreement_calibration(spread, latents, actions)
    assert calibrated.spearman == pytest.approx(1.0) and calibrated.pearson > 0.9
    errors = [e for _, e in calibrated.bins]
    assert errors == sorted(errors) and calibrated.steps == latents.shape[0] * (
        latents.shape[1] - 1
    )


def test_a_model_without_an_ensemble_is_named():
    from tests.diagnostics.test_rollouts import model

    m, b, latents, actions = system()
    with pytest.raises(ValueError, match="model.dynamics_ensemble=K"):
        disagreement_calibration(model(m, b), latents, actions)


def test_the_penalty_adds_the_members_disagreement_along_each_path():
    from tensordict import TensorDict

    from tcwm_rl.planners import GoalLatentCost, UncertaintyPenalty

    m, b, latents, actions = system()
    v = torch.ones(latents.shape[-1])
    paths = TensorDict(
        {
            "latent": latents[:, None, :4],  # [N, S=1, T + 1, Z]
            "action": actions[:, None, :3],
            "goal_latent": torch.zeros(latents.shape[0], 1, latents.shape[-1]),
        },
        batch_size=[latents.shape[0], 1],
    )
    plain = GoalLatentCost()(paths.clone()).get("cost")
    same = ensemble_model([Biased(m, b, 1.0, v)] * 2)
    spread = ensemble_model([Biased(m, b, 0.5, v), Biased(m, b, 1.5, v)])
    unchanged = UncertaintyPenalty(GoalLatentCost(), same, 2.0)(paths.clone()).get("cost")
    torch.testing.assert_close(unchanged, plain)
    penalty = UncertaintyPenalty(GoalLatentCost(), spread, 2.0)
    penalised = penalty(paths.clone()).get("cost")
    expected = 2.0 * penalty.disagreement(paths["latent"], paths["action"])
    torch.testing.assert_close(penalised - plain, expected)
    assert (expected > 0).all()
    from tests.diagnostics.test_rollouts import model

    with pytest.raises(ValueError, match="dynamics_ensemble"):
        UncertaintyPenalty(GoalLatentCost(), model(m, b), 1.0)
