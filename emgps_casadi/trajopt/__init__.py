"""Trajectory optimisation on (fitted or exact) linear dynamics: LQR and, later, the GPS baselines (SPEC §8)."""

from .kl_lqr import KLLQRResult, kl_lqr
from .lqr import finite_horizon_lqr

__all__ = ["KLLQRResult", "finite_horizon_lqr", "kl_lqr"]
