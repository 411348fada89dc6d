"""Counterfactual interventions: from real states, the model's predicted next latent under an
action against the encoded outcome of executing that action in the real env (reset to the
state), for the logged action and for actions the data rarely holds. A model that learnt
only the behaviour policy's action effects predicts the logged outcome well and the
intervened one badly (``benchmarks/tworoom_wall_probe.py``'s wall pushes, generalised).

The env part (reset to a state, execute, render, encode) is the caller's
(``recipes/diagnose.py`` for the goal envs); this compares the latents.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from tcwm_rl.models.world_model import LatentWorldModel


@dataclass(frozen=True)
class InterventionError:
    """One-step prediction error against the real env's outcome.

    Attributes:
        logged: the mean squared latent error under the logged actions, over ``scale``.
        intervened: the same under the intervened actions.
        ratio: ``intervened / logged``: ~1 the model knows the intervened actions' effects as
            well as the logged ones; >> 1 only the behaviour policy's.
        probes: the states probed.
    """

    logged: float
    intervened: float
    ratio: float
    probes: int


@torch.no_grad()
def intervention_error(
    world_model: LatentWorldModel,
    windows: torch.Tensor,
    past_actions: torch.Tensor,
    logged: torch.Tensor,
    intervened: torch.Tensor,
    logged_outcome: torch.Tensor,
    intervened_outcome: torch.Tensor,
    scale: float,
) -> InterventionError:
    """Predicted against real next latents under logged and intervened actions.

    Args:
        world_model: the model.
        windows: each probe's real latents ``[K, h, Z]``, the current one last (``h`` the
            model's history).
        past_actions: the actions between them ``[K, h - 1, A]`` (``[K, 0, A]`` when Markov).
        logged: the logged action from the current state ``[K, A]``, as the model takes it.
        intervened: the intervened action ``[K, A]``.
        logged_outcome: the encoded real outcome of ``logged`` ``[K, Z]``.
        intervened_outcome: the encoded real outcome of ``intervened`` ``[K, Z]``.
        scale: the data's mean squared random-pair latent distance (the normaliser).

    Returns:
        The errors and their ratio.

    Raises:
        ValueError: if the window is not the model's history.
    """
    k, h = windows.shape[:2]
    if h != world_model.history or past_actions.shape[:2] != (k, h - 1):
        raise ValueError(
            f"intervention_error: windows [K, history={world_model.history}, Z] and past "
            f"actions [K, history - 1, A], got {list(windows.shape)} and "
            f"{list(past_actions.shape)}."
        )
    past = {}
    if h > 1:
        past = {"past_latents": windows[:, :-1], "past_actions": past_actions}

    def error(action: torch.Tensor, outcome: torch.Tensor) -> float:
        predicted = world_model.rollout(windows[:, -1], action[:, None], **past)[:, -1]
        return float((predicted.float() - outcome.float()).pow(2).sum(-1).mean()) / scale

    logged_error = error(logged, logged_outcome)
    intervened_error = error(intervened, intervened_outcome)
    if logged_error > 0:
        ratio = intervened_error / logged_error
    else:  # an exact model of the logged actions
        ratio = 1.0 if intervened_error == 0 else float("inf")
    return InterventionError(logged_error, intervened_error, ratio, k)
