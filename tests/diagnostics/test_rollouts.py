"""The dynamics diagnostics on models with a known answer: an exact model of a linear system
has no rollout error and moves with its action; one that ignores actions drifts and does not;
latent distance that is the state's orders goals perfectly."""

import pytest
import torch
from tensordict.nn import TensorDictModule
from torch import nn

from tcwm_rl.diagnostics import action_sensitivity, goal_distance_quality, rollout_error
from tcwm_rl.models import LatentWorldModel

Z, A, N, T = 4, 2, 6, 20


class LinearDynamics(nn.Module):
    """z' = M z + B a (per position of a window too); ``use_action=False`` drops B a."""

    def __init__(self, m: torch.Tensor, b: torch.Tensor, use_action: bool = True) -> None:
        super().__init__()
        self.m, self.b, self.use_action = m, b, use_action

    def forward(self, latent: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return latent @ self.m.T + (action @ self.b.T if self.use_action else 0.0)


def system(seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    m = 0.9 * torch.linalg.qr(torch.randn(Z, Z, generator=g))[0]
    b = torch.randn(Z, A, generator=g)
    actions = torch.rand(N, T, A, generator=g) * 2 - 1
    latents = [torch.randn(N, Z, generator=g)]
    for t in range(T - 1):
        latents.append(latents[-1] @ m.T + actions[:, t] @ b.T)
    return m, b, torch.stack(latents, 1), actions


def model(m, b, use_action=True, history=1):
    encoder = TensorDictModule(nn.Identity(), in_keys=["observation"], out_keys=["latent"])
    dynamics = TensorDictModule(
        LinearDynamics(m, b, use_action),
        in_keys=["latent", "action"],
        out_keys=[("next", "latent")],
    )
    return LatentWorldModel(encoder, dynamics, history=history)


@pytest.mark.parametrize("history", [1, 3])
def test_an_exact_model_has_no_rollout_error_and_moves_with_its_action(history):
    m, b, latents, actions = system()
    wm = model(m, b, history=history)
    error = rollout_error(wm, latents, actions, horizon=5)
    assert error.horizons == [1, 2, 3, 4, 5] and error.starts > N
    assert max(error.mse) < 1e-8 and abs(error.slope) < 1e-8
    assert action_sensitivity(wm, latents, actions).ratio > 0.1


def test_a_model_that_ignores_actions_drifts_and_does_not_move():
    m, b, latents, actions = system()
    blind = model(m, b, use_action=False)
    error = rollout_error(blind, latents, actions, horizon=5)
    assert error.normalized[0] > 0.01 and error.slope > 0
    assert error.normalized == sorted(error.normalized)  # grows with the horizon
    sensitivity = action_sensitivity(blind, latents, actions)
    assert sensitivity.ratio == 0.0 and sensitivity.real_spread > 0
    assert sensitivity.per_step == 0.0 and sensitivity.real_step > 0


def test_in_an_action_driven_system_a_swap_moves_as_far_as_two_real_steps():
    """z' = z + B a: a step is its action alone, so swapping in an independent action moves the
    prediction by E|B (a - a')|^2 = 2 E|B a|^2, twice a real step."""
    m, b, _, _ = system()
    g = torch.Generator().manual_seed(1)
    actions = torch.rand(N, T, A, generator=g) * 2 - 1
    steps = torch.cat([torch.zeros(N, 1, Z), (actions @ b.T)[:, :-1]], 1)  # z_t+1 - z_t = B a_t
    latents = steps.cumsum(1) + torch.randn(N, 1, Z, generator=g)
    exact = model(torch.eye(Z), b)
    assert max(rollout_error(exact, latents, actions, horizon=3).mse) < 1e-8
    sensitivity = action_sensitivity(exact, latents, actions, pairs=4096)
    assert sensitivity.per_step == pytest.approx(2.0, rel=0.15)


def test_goal_distance_quality_reads_how_latents_order_states():
    _, _, states, _ = system()
    assert goal_distance_quality(states * 3 + 1, states) == pytest.approx(1.0)
    noise = torch.randn(N, T, Z, generator=torch.Generator().manual_seed(1))
    assert abs(goal_distance_quality(noise, states)) < 0.4
    with pytest.raises(ValueError, match="no trajectory's state moves"):
        goal_distance_quality(states, torch.zeros(N, T, 2))


def test_shapes_that_do_not_fit_are_named():
    m, b, latents, actions = system()
    wm = model(m, b, history=3)
    with pytest.raises(ValueError, match="at least 8"):
        rollout_error(wm, latents[:, :7], actions[:, :7], horizon=5)
    with pytest.raises(ValueError, match=r"latents \[N, T, Z\] and actions \[N, T, A\]"):
        action_sensitivity(wm, latents, actions[:, :-1])
    with pytest.raises(ValueError, match="horizon must be >= 1"):
        rollout_error(wm, latents, actions, horizon=0)


def test_a_proprio_head_read_on_exact_rollouts_has_no_error():
    from tcwm_rl.diagnostics import proprio_rollout_error

    m, b, latents, actions = system()
    head = nn.Linear(Z, 2, bias=False)
    with torch.no_grad():
        head.weight.copy_(torch.randn(2, Z, generator=torch.Generator().manual_seed(5)))
    proprio = head(latents).detach()  # the real proprio: a linear read-out of the state
    wm = model(m, b)
    with pytest.raises(ValueError, match="no proprio_head"):
        proprio_rollout_error(wm, latents, actions, proprio, horizon=3)
    wm.proprio_head = TensorDictModule(head, in_keys=["latent"], out_keys=["proprio_prediction"])
    assert max(proprio_rollout_error(wm, latents, actions, proprio, horizon=3)) < 1e-10
    blind = model(m, b, use_action=False)
    blind.proprio_head = wm.proprio_head
    errors = proprio_rollout_error(blind, latents, actions, proprio, horizon=3)
    assert errors[0] > 1e-3 and errors == sorted(errors)


class SecondOrder(nn.Module):
    """z' = 2 z - z_prev + B a at each window position: the state's velocity lives in the past
    frame, so the current frame alone is ambiguous (the first position takes z_prev = z)."""

    def __init__(self, b: torch.Tensor) -> None:
        super().__init__()
        self.b = b

    def forward(self, latent: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        prev = torch.cat([latent[..., :1, :], latent[..., :-1, :]], dim=-2)
        return 2 * latent - prev + action @ self.b.T


def test_memory_shows_when_the_current_frame_alone_is_ambiguous():
    from tcwm_rl.diagnostics import history_error

    g = torch.Generator().manual_seed(4)
    b = 0.1 * torch.randn(Z, A, generator=g)
    actions = torch.rand(N, 12, A, generator=g) * 2 - 1
    latents = [torch.randn(N, Z, generator=g)]
    latents.append(latents[0] + 0.3 * torch.randn(N, Z, generator=g))  # a velocity per trajectory
    for t in range(1, 11):
        latents.append(2 * latents[-1] - latents[-2] + actions[:, t] @ b.T)
    latents = torch.stack(latents, 1)
    encoder = TensorDictModule(nn.Identity(), in_keys=["observation"], out_keys=["latent"])
    dynamics = TensorDictModule(
        SecondOrder(b), in_keys=["latent", "action"], out_keys=[("next", "latent")]
    )
    wm = LatentWorldModel(encoder, dynamics, history=3)
    alone, *_, full = history_error(wm, latents, actions)
    assert full < 1e-10 < 1e-3 < alone  # exact with its window, wrong from one frame
