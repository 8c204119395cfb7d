"""Trajectory optimisation on (fitted or exact) linear dynamics: LQR and, later, the GPS baselines (SPEC §8)."""

from .kl_lqr import KLLQRResult, kl_lqr
from .lqr import finite_horizon_lqr
from .pi2 import PI2Result, pi2_update

__all__ = ["KLLQRResult", "PI2Result", "finite_horizon_lqr", "kl_lqr", "pi2_update"]
