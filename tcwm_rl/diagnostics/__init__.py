"""Measures of a world model's health (embedding collapse, where a latent slice acts)."""

from tcwm_rl.diagnostics.collapse import effective_rank
from tcwm_rl.diagnostics.perturbation import (
    ContextSplit,
    decoded_change,
    reconstruction_sensitivity,
    swap_slice,
)

__all__ = [
    "ContextSplit",
    "decoded_change",
    "effective_rank",
    "reconstruction_sensitivity",
    "swap_slice",
]
