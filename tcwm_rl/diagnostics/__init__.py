"""Measures of a world model's health (embedding collapse, what a latent encodes, where a
latent slice acts, how its rollouts drift and move with actions, what it predicts for actions
executed off the data)."""

from tcwm_rl.diagnostics.collapse import latent_spread, linear_probe_r2
from tcwm_rl.diagnostics.exploitation import ExploitationGap, exploitation_gap, paired_change
from tcwm_rl.diagnostics.interventions import InterventionError, intervention_error
from tcwm_rl.diagnostics.neighbours import StateField, neighbour_retrieval, neighbour_state_errors
from tcwm_rl.diagnostics.perturbation import (
    ContextSplit,
    decoded_change,
    reconstruction_sensitivity,
    swap_slice,
)
from tcwm_rl.diagnostics.rollouts import (
    ActionSensitivity,
    RolloutError,
    action_sensitivity,
    goal_distance_quality,
    history_error,
    proprio_rollout_error,
    rollout_error,
)
from tcwm_rl.diagnostics.uncertainty import Calibration, disagreement_calibration
from tcwm_rl.objectives.statistics import effective_rank

__all__ = [
    "ActionSensitivity",
    "Calibration",
    "ContextSplit",
    "ExploitationGap",
    "InterventionError",
    "RolloutError",
    "action_sensitivity",
    "goal_distance_quality",
    "history_error",
    "intervention_error",
    "rollout_error",
    "StateField",
    "decoded_change",
    "disagreement_calibration",
    "effective_rank",
    "exploitation_gap",
    "latent_spread",
    "linear_probe_r2",
    "neighbour_retrieval",
    "neighbour_state_errors",
    "paired_change",
    "proprio_rollout_error",
    "reconstruction_sensitivity",
    "swap_slice",
]
