"""Quadratic tracking cost and the observed cost channel (SPEC §1, paper eq. 4)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def check_psd(name: str, M: np.ndarray, strict: bool) -> np.ndarray:
    """Return ``M`` as a float array after checking it is square, symmetric and PSD (PD if strict)."""
    M = np.asarray(M, dtype=float)
    if M.ndim != 2 or M.shape[0] != M.shape[1]:
        raise ValueError(f"{name} must be a square matrix, got shape {M.shape}")
    if not np.all(np.isfinite(M)):
        raise ValueError(f"{name} contains NaN or infinite values")
    if not np.allclose(M, M.T, rtol=1e-10, atol=1e-12):
        raise ValueError(f"{name} must be symmetric")
    eig = np.linalg.eigvalsh(M)
    if strict and eig.min() <= 0:
        raise ValueError(f"{name} must be positive definite (smallest eigenvalue {eig.min():g})")
    if not strict and eig.min() < -1e-12 * max(1.0, abs(eig).max()):
        raise ValueError(f"{name} must be positive semidefinite (smallest eigenvalue {eig.min():g})")
    return M


@dataclass(frozen=True)
class QuadraticCost:
    """``Y_k = (x-x*)ᵀ Qx (x-x*) + (u-u*)ᵀ Qu (u-u*)`` and ``y_k = exp(-β Y_k)``.

    Parameters
    ----------
    Qx : array [nx, nx], symmetric positive semidefinite.
    Qu : array [nu, nu], symmetric positive definite.
    x_target : array [nx]
    u_target : array [nu]
    beta : float
        Scale of the observed-cost transform ``y = exp(-β Y)`` (SPEC §1 [fill]); the paper uses 1.
    """

    Qx: np.ndarray
    Qu: np.ndarray
    x_target: np.ndarray
    u_target: np.ndarray
    beta: float = 1.0

    def __post_init__(self):
        Qx = check_psd("Qx", self.Qx, strict=False)
        Qu = check_psd("Qu", self.Qu, strict=True)
        xt = np.asarray(self.x_target, dtype=float).reshape(-1)
        ut = np.asarray(self.u_target, dtype=float).reshape(-1)
        if xt.shape != (Qx.shape[0],):
            raise ValueError(f"x_target must have shape ({Qx.shape[0]},) to match Qx, got {xt.shape}")
        if ut.shape != (Qu.shape[0],):
            raise ValueError(f"u_target must have shape ({Qu.shape[0]},) to match Qu, got {ut.shape}")
        if not (np.isfinite(self.beta) and self.beta > 0):
            raise ValueError(f"beta must be a positive number, got {self.beta}")
        for name, arr in (("Qx", Qx), ("Qu", Qu), ("x_target", xt), ("u_target", ut)):
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)
        object.__setattr__(self, "beta", float(self.beta))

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

    def y(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Return the observed cost ``y_k = exp(-β Y_k)`` (paper eq. 4 with scale β)."""
        return np.exp(-self.beta * self.Y(x, u))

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

    def y_derivatives(self, x: np.ndarray, u: np.ndarray):
        """Return ``(y_x, y_u, y_xx, y_uu, y_ux)`` of ``y = exp(-β Y)`` at one point."""
        Yx, Yu, Yxx, Yuu, Yux = self.derivatives(x, u)
        y = float(self.y(x, u))
        b = self.beta
        return (
            -b * y * Yx,
            -b * y * Yu,
            y * (b * b * np.outer(Yx, Yx) - b * Yxx),
            y * (b * b * np.outer(Yu, Yu) - b * Yuu),
            y * (b * b * np.outer(Yu, Yx) - b * Yux),
        )
