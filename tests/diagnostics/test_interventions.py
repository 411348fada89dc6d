"""Counterfactual interventions on models with a known answer: an exact model predicts every
executed action's outcome; one that learnt only the logged (zero) actions' effect does not."""

import math

import pytest
import torch

from tcwm_rl.diagnostics import intervention_error
from tests.diagnostics.test_rollouts import A, N, Z, model, system

K = N  # one probe per trajectory


def probes(m, b, history):
    """Real windows of the linear system and the outcomes of logged (zero) and random actions."""
    _, _, latents, actions = system()
    windows = latents[:K, :history]
    past = actions[:K, : history - 1]
    logged = torch.zeros(K, A)
    intervened = torch.rand(K, A, generator=torch.Generator().manual_seed(2)) * 2 - 1
    current = windows[:, -1]
    outcomes = [current @ m.T + a @ b.T for a in (logged, intervened)]
    return windows, past, logged, intervened, outcomes


@pytest.mark.parametrize("history", [1, 3])
def test_an_exact_model_predicts_every_executed_action(history):
    m, b, *_ = system()
    windows, past, logged, intervened, outcomes = probes(m, b, history)
    result = intervention_error(
        model(m, b, history=history), windows, past, logged, intervened, *outcomes, scale=1.0
    )
    assert result.logged < 1e-10 and result.intervened < 1e-10
    assert result.ratio == 1.0 and result.probes == K


def test_a_model_of_the_logged_actions_only_fails_the_intervened_ones():
    m, b, *_ = system()
    windows, past, logged, intervened, outcomes = probes(m, b, 1)
    blind = model(m, b, use_action=False)  # right for the data's zero actions only
    result = intervention_error(blind, windows, past, logged, intervened, *outcomes, scale=2.0)
    assert result.logged < 1e-10 and result.intervened > 0.01 and math.isinf(result.ratio)


def test_a_window_of_another_history_is_named():
    m, b, *_ = system()
    windows, past, logged, intervened, outcomes = probes(m, b, 2)
    with pytest.raises(ValueError, match="history=3"):
        intervention_error(
            model(m, b, history=3), windows, past, logged, intervened, *outcomes, 1.0
        )
    assert windows.shape[-1] == Z
