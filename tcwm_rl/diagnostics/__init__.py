"""Measures of a world model's health (embedding collapse, where a latent slice acts)."""

from tcwm_rl.diagnostics.collapse import effective_rank
from tcwm_rl.diagnostics.perturbation import reconstruction_sensitivity

__all__ = ["effective_rank", "reconstruction_sensitivity"]
