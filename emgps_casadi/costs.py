"""Quadratic tracking cost and the names of the cost channel (SPEC §1, §6).

The cost channel is what the dynamics fit models as its output row: ``"linear"``,
``y = -β·Y``, or ``"exp"``, the paper's ``y = exp(-β·Y)`` (eq. 4). The channel and its scale
β are settings of the dynamics fit (``DynamicsSettings.cost_channel``, ``cost_scale``), the
one place β lives; :data:`COST_CHANNELS` is the vocabulary every layer checks against.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .errors import UsageError

COST_CHANNELS = ("linear", "exp")
"""Transforms ``y = h(Y)`` of the cost channel: ``-β·Y`` or ``exp(-β·Y)`` (SPEC §1)."""


def check_cost_channel(channel: str) -> str:
    """Return ``channel`` if it names a cost channel; raise ``ValueError`` naming the choices otherwise."""
    if channel not in COST_CHANNELS:
        raise UsageError(f"cost_channel: unknown value {channel!r} (choose from {', '.join(COST_CHANNELS)})")
    return channel


def check_psd(name: str, M: np.ndarray, strict: bool) -> np.ndarray:
    """Return ``M`` as a float array after checking it is square, symmetric and PSD (PD if strict)."""
    M = np.asarray(M, dtype=float)
    if M.ndim != 2 or M.shape[0] != M.shape[1]:
        raise UsageError(f"{name} must be a square matrix, got shape {M.shape}")
    if not np.all(np.isfinite(M)):
        raise UsageError(f"{name} contains NaN or infinite values")
    if not np.allclose(M, M.T, rtol=1e-10, atol=1e-12):
        raise UsageError(f"{name} must be symmetric")
    eig = np.linalg.eigvalsh(M)
    if strict and eig.min() <= 0:
        raise UsageError(f"{name} must be positive definite (smallest eigenvalue {eig.min():g})")
    if not strict and eig.min() < -1e-12 * max(1.0, abs(eig).max()):
        raise UsageError(f"{name} must be positive semidefinite (smallest eigenvalue {eig.min():g})")
    return M


@dataclass(frozen=True)
class QuadraticCost:
    """``Y_k = (x-x*)ᵀ Qx (x-x*) + (u-u*)ᵀ Qu (u-u*)``.

    Parameters
    ----------
    Qx : array [nx, nx], symmetric positive semidefinite.
    Qu : array [nu, nu], symmetric positive definite.
    x_target : array [nx]
    u_target : array [nu]
    """

    Qx: np.ndarray
    Qu: np.ndarray
    x_target: np.ndarray
    u_target: np.ndarray

    def __post_init__(self):
        Qx = check_psd("Qx", self.Qx, strict=False)
        Qu = check_psd("Qu", self.Qu, strict=True)
        xt = np.asarray(self.x_target, dtype=float).reshape(-1)
        ut = np.asarray(self.u_target, dtype=float).reshape(-1)
        if xt.shape != (Qx.shape[0],):
            raise UsageError(f"x_target must have shape ({Qx.shape[0]},) to match Qx, got {xt.shape}")
        if ut.shape != (Qu.shape[0],):
            raise UsageError(f"u_target must have shape ({Qu.shape[0]},) to match Qu, got {ut.shape}")
        for name, arr in (("Qx", Qx), ("Qu", Qu), ("x_target", xt), ("u_target", ut)):
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)

    @property
    def nx(self) -> int:
        return self.Qx.shape[0]

    @property
    def nu(self) -> int:
        return self.Qu.shape[0]

    def state_cost(self, x: np.ndarray) -> np.ndarray:
        """Return ``(x-x*)ᵀ Qx (x-x*)`` over any leading dimensions of ``x``."""
        dx = np.asarray(x, dtype=float) - self.x_target
        return np.einsum("...i,ij,...j->...", dx, self.Qx, dx)

    def action_cost(self, u: np.ndarray) -> np.ndarray:
        """Return ``(u-u*)ᵀ Qu (u-u*)`` over any leading dimensions of ``u``."""
        du = np.asarray(u, dtype=float) - self.u_target
        return np.einsum("...i,ij,...j->...", du, self.Qu, du)

    def Y(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Return the quadratic cost ``Y_k`` (broadcast over leading dimensions)."""
        return self.state_cost(x) + self.action_cost(u)

    def derivatives(self, x: np.ndarray, u: np.ndarray):
        """Return ``(Y_x, Y_u, Y_xx, Y_uu, Y_ux)`` of ``Y`` at one point ``(x, u)``."""
        x = np.asarray(x, dtype=float)
        u = np.asarray(u, dtype=float)
        return (
            2.0 * self.Qx @ (x - self.x_target),
            2.0 * self.Qu @ (u - self.u_target),
            2.0 * self.Qx,
            2.0 * self.Qu,
            np.zeros((self.nu, self.nx)),
        )
