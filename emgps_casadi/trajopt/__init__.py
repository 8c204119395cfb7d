"""Trajectory optimisation on (fitted or exact) linear dynamics: LQR and, later, the GPS baselines (SPEC §8)."""

from .kl_lqr import KLLQRResult, kl_lqr, kl_lqr_per_step
from .lqr import finite_horizon_lqr
from .pi2 import PI2Result, pi2_update
from .pilqr import PILQRResult, pilqr_update

__all__ = ["KLLQRResult", "PI2Result", "PILQRResult", "finite_horizon_lqr", "kl_lqr", "kl_lqr_per_step",
           "pi2_update", "pilqr_update"]
