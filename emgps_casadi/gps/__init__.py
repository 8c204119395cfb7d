"""Guided policy search: the algorithms that alternate local controllers and the global policy (SPEC §8–9)."""

from .linearize import linearize_policy

__all__ = ["linearize_policy"]
