"""Measures of a world model's health (embedding collapse, ...)."""

from tcwm_rl.diagnostics.collapse import effective_rank

__all__ = ["effective_rank"]
