"""Finite-horizon LQR with affine dynamics and a tracking cost (a tested Riccati recursion)."""

from __future__ import annotations

import numpy as np

from ..controllers import LinearGaussianController
from ..costs import QuadraticCost
from ..numerics import symmetrise
from ..errors import UsageError


def _time_varying(name: str, M, K: int, ndim: int) -> np.ndarray:
    M = np.asarray(M, dtype=float)
    if M.ndim == ndim:
        return np.broadcast_to(M, (K,) + M.shape)
    if M.ndim == ndim + 1 and M.shape[0] == K:
        return M
    raise UsageError(f"{name} must have {ndim} dimensions (time-invariant) or {ndim + 1} with K={K} first, got {M.shape}")


def finite_horizon_lqr(A, B, c, cost: QuadraticCost, K: int, variance: float = 1e-6) -> LinearGaussianController:
    """Return the controller minimising ``Σ_{k=1..K} Y_k(x_k, u_k)`` for ``x' = A_k x + B_k u + c_k``.

    The backward Riccati recursion for the value ``V_k(x) = xᵀP_k x + 2p_kᵀx + const`` with
    ``V_{K+1} = 0`` (the last state carries no cost, SPEC §1) gives ``u_k = F_k x + e_k``.
    ``A, B, c`` are time-invariant (``[nx,nx]``, ``[nx,nu]``, ``[nx]``) or time-major with ``K``
    first. The returned controller has covariance ``variance·I`` at every step.
    """
    if K < 1:
        raise UsageError(f"K must be positive, got {K}")
    A = _time_varying("A", A, K, 2)
    B = _time_varying("B", B, K, 2)
    c = _time_varying("c", c, K, 1)
    nx, nu = B.shape[1], B.shape[2]
    if A.shape[1:] != (nx, nx) or c.shape[1:] != (nx,) or (cost.nx, cost.nu) != (nx, nu):
        raise UsageError(f"inconsistent shapes: A {A.shape}, B {B.shape}, c {c.shape}, cost nx={cost.nx} nu={cost.nu}")
    Qx, Qu = cost.Qx, cost.Qu
    F = np.zeros((K, nu, nx))
    e = np.zeros((K, nu))
    P, p = np.zeros((nx, nx)), np.zeros(nx)
    for k in range(K - 1, -1, -1):
        Ak, Bk = A[k], B[k]
        Pc_p = P @ c[k] + p
        Hxx = Qx + Ak.T @ P @ Ak
        Huu = Qu + Bk.T @ P @ Bk
        Hux = Bk.T @ P @ Ak
        hx = -Qx @ cost.x_target + Ak.T @ Pc_p
        hu = -Qu @ cost.u_target + Bk.T @ Pc_p
        L = np.linalg.cholesky(symmetrise(Huu))
        F[k] = -np.linalg.solve(L.T, np.linalg.solve(L, Hux))
        e[k] = -np.linalg.solve(L.T, np.linalg.solve(L, hu))
        P = Hxx + Hux.T @ F[k]
        P = symmetrise(P)
        p = hx + Hux.T @ e[k]
    return LinearGaussianController.constant(K, nx, nu, variance=variance).with_params(F=F, e=e)
