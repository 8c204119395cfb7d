"""Trajectory optimisation on (fitted or exact) linear dynamics: LQR and, later, the GPS baselines (SPEC §8)."""

from .lqr import finite_horizon_lqr

__all__ = ["finite_horizon_lqr"]
