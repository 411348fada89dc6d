import math

import pytest
import torch

from tcwm_rl.diagnostics import StateField, neighbour_state_errors

FIELDS = {
    "agent": StateField((0, 1)),
    "block": StateField((2, 3)),
    "angle": StateField((4,), angle=True),
}


def states(n: int, generator: torch.Generator) -> torch.Tensor:
    pos = torch.rand(n, 4, generator=generator) * 500
    angle = torch.rand(n, 1, generator=generator) * 2 * math.pi
    return torch.cat([pos, angle], 1)


def test_an_encoded_field_has_near_neighbours_and_an_ignored_one_sits_at_chance():
    g = torch.Generator().manual_seed(0)
    ref, query = states(4000, g), states(500, g)

    def agent_only_latent(s: torch.Tensor) -> torch.Tensor:
        return s[:, :2] / 100

    errors = neighbour_state_errors(
        agent_only_latent(query), agent_only_latent(ref), query, ref, FIELDS
    )
    assert errors["agent"]["neighbour"] < 0.1 * errors["agent"]["chance"]
    for name in ("block", "angle"):  # not in the latent: no better than a random frame
        assert errors[name]["neighbour"] == pytest.approx(errors[name]["chance"], rel=0.2)
    assert errors["angle"]["chance"] == pytest.approx(math.pi / 2, rel=0.15)


def test_angle_error_wraps_around():
    field = StateField((0,), angle=True)
    a, b = torch.tensor([[0.1], [3.1]]), torch.tensor([[2 * math.pi - 0.1], [-3.1]])
    torch.testing.assert_close(field.error(a, b), torch.tensor([0.2, 2 * math.pi - 6.2]))


def test_mismatched_rows_and_bad_fields_are_refused():
    with pytest.raises(ValueError, match="one state row per latent"):
        neighbour_state_errors(
            torch.zeros(3, 2), torch.zeros(4, 2), torch.zeros(2, 5), torch.zeros(4, 5), FIELDS
        )
    with pytest.raises(ValueError, match="one column for an angle"):
        StateField((0, 1), angle=True)


def test_neighbour_retrieval_is_near_0_for_the_state_itself_and_1_for_a_constant_latent():
    from tcwm_rl.diagnostics import neighbour_retrieval

    g = torch.Generator().manual_seed(0)
    trajectories = torch.rand(8, 50, 3, generator=g)  # [N, T, S] states across 8 episodes
    assert neighbour_retrieval(trajectories, trajectories) < 0.3
    constant = torch.zeros(8, 50, 4)  # every frame's nearest latent is an arbitrary one
    assert neighbour_retrieval(constant, trajectories) == pytest.approx(1.0, abs=0.25)
