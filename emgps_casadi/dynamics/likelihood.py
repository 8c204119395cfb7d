"""The identification Kalman likelihood as a CasADi graph, maximised by IPOPT (SPEC §2.5).

``log p(x̃_1 .. x̃_{K+1} | A, B, c, Q, m1, P1)`` for ``N`` rollouts with known inputs and the
known measurement covariance ``R``; it is the likelihood that
:func:`emgps_casadi.inference.kalman_smoother` computes numerically on the identification
LGSSM (the tests check that they agree), written for exact first and second derivatives.

The parameters are ``θ = (vec A, vec B, c, vech L_Q, m1, vech L_P1)`` with ``Q = L_Q L_Qᵀ`` and
``P1 = L_P1 L_P1ᵀ`` lower-triangular Cholesky factors (``vec`` column-major, ``vech`` the
lower triangle row by row). Their diagonals are bounded below, which makes the factors
unique and the covariances positive definite.

Graph structure: the covariance recursion does not depend on the data, so it runs once in
small SX step functions; the means of all rollouts move together as ``[nx, N]`` MX
matrices. The graph is built once per shape ``(nx, nu, K, N)`` and noise level, and cached.
"""

from __future__ import annotations

import logging
import time
from functools import lru_cache
from typing import NamedTuple

import casadi as ca
import numpy as np

from .identify import IdentifiedModel, model_loglik
from .posterior import floor_eigenvalues

_LOG_2PI = float(np.log(2.0 * np.pi))
log = logging.getLogger(__name__)


class ThetaLayout(NamedTuple):
    """Slices of the identification parameters inside ``θ``."""

    A: slice
    B: slice
    c: slice
    LQ: slice
    m1: slice
    LP: slice
    size: int
    tril: tuple
    """``np.tril_indices(nx)``: the order of ``vech``."""
    diag_LQ: np.ndarray
    """Positions in ``θ`` of the diagonal of ``L_Q``."""
    diag_LP: np.ndarray
    """Positions in ``θ`` of the diagonal of ``L_P1``."""


def theta_layout(nx: int, nu: int) -> ThetaLayout:
    """Return the layout of the identification parameters ``θ``."""
    nt = nx * (nx + 1) // 2
    sizes = [("A", nx * nx), ("B", nx * nu), ("c", nx), ("LQ", nt), ("m1", nx), ("LP", nt)]
    out, pos = {}, 0
    for name, n in sizes:
        out[name] = slice(pos, pos + n)
        pos += n
    rows, cols = np.tril_indices(nx)
    on_diag = np.flatnonzero(rows == cols)
    return ThetaLayout(
        **out, size=pos, tril=(rows, cols), diag_LQ=out["LQ"].start + on_diag, diag_LP=out["LP"].start + on_diag
    )


def pack_theta(A, B, c, Q, x1_mean, x1_cov, min_variance: float = 1e-6) -> np.ndarray:
    """Return ``θ`` for a model (covariances floored at ``min_variance`` before factorising)."""
    nx, nu = np.shape(B)
    lay = theta_layout(nx, nu)
    LQ = np.linalg.cholesky(floor_eigenvalues(Q, min_variance))
    LP = np.linalg.cholesky(floor_eigenvalues(x1_cov, min_variance))
    theta = np.empty(lay.size)
    theta[lay.A] = np.asarray(A, float).reshape(-1, order="F")
    theta[lay.B] = np.asarray(B, float).reshape(-1, order="F")
    theta[lay.c] = c
    theta[lay.LQ] = LQ[lay.tril]
    theta[lay.m1] = x1_mean
    theta[lay.LP] = LP[lay.tril]
    return theta


def unpack_theta(theta, nx: int, nu: int):
    """Return ``(A, B, c, Q, x1_mean, x1_cov)`` from ``θ`` (inverse of :func:`pack_theta`)."""
    theta = np.asarray(theta, dtype=float).reshape(-1)
    lay = theta_layout(nx, nu)
    LQ = np.zeros((nx, nx))
    LQ[lay.tril] = theta[lay.LQ]
    LP = np.zeros((nx, nx))
    LP[lay.tril] = theta[lay.LP]
    return (
        theta[lay.A].reshape(nx, nx, order="F"), theta[lay.B].reshape(nx, nu, order="F"), theta[lay.c].copy(),
        LQ @ LQ.T, theta[lay.m1].copy(), LP @ LP.T,
    )


def _upper_inverse(U: ca.SX) -> ca.SX:
    """Return ``U⁻¹`` of an upper-triangular SX matrix by back substitution (no dense solve)."""
    n = U.shape[0]
    X = ca.SX.zeros(n, n)
    for j in range(n):
        X[j, j] = 1.0 / U[j, j]
        for i in range(j - 1, -1, -1):
            acc = 0
            for m in range(i + 1, j + 1):
                acc = acc + U[i, m] * X[m, j]
            X[i, j] = -acc / U[i, i]
    return X


@lru_cache(maxsize=8)
def _kernels(nx: int, nu: int, noise: tuple):
    """Return the SX kernels ``unpack: θ -> (A, B, c, Q, m1, P1)`` and one covariance step.

    ``cov_step(P, A, Q) -> (G, S⁻¹, log det S, P_next)`` with ``S = P + R`` (``C = I``),
    ``G = P S⁻¹ = I - R S⁻¹``, ``P_{k|k} = P - P S⁻¹ P = R - R S⁻¹ R`` and
    ``P_next = A P_{k|k} Aᵀ + Q``. The covariances do not depend on the data. ``R = diag(noise)``
    is a constant of the kernel, and ``S`` is inverted through its Cholesky factor: both
    keep the kernel, and so the exact Hessian, small. Per-step kernels called ``K + 1``
    times build much faster than one flat SX function of the whole pass.
    """
    lay = theta_layout(nx, nu)
    th = ca.SX.sym("theta", lay.size)

    def tril(v):
        L = ca.SX.zeros(nx, nx)
        for i, (r, c) in enumerate(zip(*lay.tril)):
            L[int(r), int(c)] = v[i]
        return L

    A = ca.reshape(th[lay.A.start : lay.A.stop], nx, nx)
    B = ca.reshape(th[lay.B.start : lay.B.stop], nx, nu)
    LQ, LP = tril(th[lay.LQ.start : lay.LQ.stop]), tril(th[lay.LP.start : lay.LP.stop])
    unpack = ca.Function(
        "unpack", [th], [A, B, th[lay.c.start : lay.c.stop], LQ @ LQ.T, th[lay.m1.start : lay.m1.stop], LP @ LP.T],
        ["theta"], ["A", "B", "c", "Q", "m1", "P1"],
    )
    r = np.asarray(noise, dtype=float)
    R = ca.SX(ca.DM(ca.Sparsity.diag(nx), r.tolist()))  # structurally diagonal: fewer operations
    P = ca.SX.sym("P", nx, nx)
    As = ca.SX.sym("A", nx, nx)
    Qs = ca.SX.sym("Q", nx, nx)
    S = P + R
    U = ca.chol(S)  # S = Uᵀ U, U upper triangular
    Ui = _upper_inverse(U)
    Sinv = Ui @ Ui.T
    logdet = 2 * ca.sum1(ca.log(ca.diag(U)))
    RS = R @ Sinv
    G = ca.SX.eye(nx) - RS
    Pf = R - RS @ R
    P_next = As @ (0.5 * (Pf + Pf.T)) @ As.T + Qs
    cov_step = ca.Function(
        "cov_step", [P, As, Qs], [G, Sinv, logdet, 0.5 * (P_next + P_next.T)],
        ["P", "A", "Q"], ["G", "Sinv", "logdet", "P_next"],
    )
    return unpack, cov_step


def _noise_key(R, nx: int) -> tuple:
    R = np.asarray(R, dtype=float)
    if R.shape != (nx, nx) or np.any(R != np.diag(np.diag(R))) or np.any(np.diag(R) <= 0):
        raise ValueError("the measurement covariance R must be diagonal with a positive diagonal (ϖ I)")
    return tuple(float(v) for v in np.diag(R))


@lru_cache(maxsize=16)
def _loglik_function(nx: int, nu: int, K: int, N: int, noise: tuple) -> ca.Function:
    unpack, cov_step = _kernels(nx, nu, noise)
    lay = theta_layout(nx, nu)
    theta = ca.MX.sym("theta", lay.size)
    Y = ca.MX.sym("Y", nx, (K + 1) * N)
    U = ca.MX.sym("U", nu, K * N)
    A, B, c, Q, m1, P = unpack(theta)
    M = ca.repmat(m1, 1, N)
    C = ca.repmat(c, 1, N)
    ll = -0.5 * N * (K + 1) * nx * _LOG_2PI
    for k in range(K + 1):
        G, Sinv, logdet, P_next = cov_step(P, A, Q)
        E = Y[:, k * N : (k + 1) * N] - M
        ll = ll - 0.5 * (N * logdet + ca.sum1(ca.sum2(E * (Sinv @ E))))
        if k < K:
            # Measurement update, then prediction, of all rollouts' means at once.
            M = A @ (M + G @ E) + B @ U[:, k * N : (k + 1) * N] + C
            P = P_next
    return ca.Function("identification_loglik", [theta, Y, U], [ll], ["theta", "Y", "U"], ["loglik"])


def identification_loglik_function(nx: int, nu: int, K: int, N: int, R) -> ca.Function:
    """Return the CasADi Function ``(θ, Y, U) -> log-likelihood`` of ``N`` rollouts.

    Parameters
    ----------
    nx, nu, K, N : int
        State and input dimensions, transitions per rollout, rollouts.
    R : array [nx, nx]
        The known measurement covariance (diagonal, positive), a constant of the graph.

    Returns
    -------
    casadi.Function
        Inputs ``theta [size]``, ``Y [nx, (K+1)·N]`` (column ``k·N + n`` is ``x̃_{k+1}`` of
        rollout ``n``; see :func:`pack_data`) and ``U [nu, K·N]``; output the summed
        log-likelihood ``-½ Σ_k [N (nx log 2π + log det S_k) + Σ_n ε_knᵀ S_k⁻¹ ε_kn]``. Built
        once per ``(nx, nu, K, N, R)`` and cached.
    """
    return _loglik_function(int(nx), int(nu), int(K), int(N), _noise_key(R, nx))


def pack_data(observations, actions):
    """Return ``(Y [nx, (K+1)·N], U [nu, K·N])``, the data layout of the CasADi graph."""
    observations = np.asarray(observations, dtype=float)
    actions = np.asarray(actions, dtype=float)
    Y = np.transpose(observations, (2, 1, 0)).reshape(observations.shape[2], -1)
    U = np.transpose(actions, (2, 1, 0)).reshape(actions.shape[2], -1)
    return Y, U


@lru_cache(maxsize=8)
def _solver(nx: int, nu: int, K: int, N: int, noise: tuple, max_iterations: int, tolerance: float):
    """Return IPOPT on ``-loglik / (N (K+1))`` with an exact Hessian, built once per shape."""
    f = _loglik_function(nx, nu, K, N, noise)
    lay = theta_layout(nx, nu)
    theta = ca.MX.sym("theta", lay.size)
    Y = ca.MX.sym("Y", nx, (K + 1) * N)
    U = ca.MX.sym("U", nu, K * N)
    p = ca.vertcat(ca.vec(Y), ca.vec(U))
    # Per-measurement scaling, so IPOPT's tolerance means the same for every data size.
    obj = -f(theta, Y, U) / (N * (K + 1))
    opts = {
        "ipopt.print_level": 0, "print_time": False, "ipopt.sb": "yes",
        "ipopt.max_iter": int(max_iterations), "ipopt.tol": float(tolerance),
        "ipopt.hessian_approximation": "exact",
    }
    return ca.nlpsol("identify", "ipopt", {"x": theta, "p": p, "f": obj}, opts)


def ipopt_fit(observations, actions, R, init: IdentifiedModel, max_iterations=3000, tolerance=1e-8,
              min_variance=1e-6, regularization=1e-6) -> IdentifiedModel:
    """Return the latent-state maximum-likelihood model found by IPOPT (SPEC §2.5).

    Maximises the Kalman likelihood of :func:`identification_loglik_function` over ``θ`` with
    IPOPT and its exact Hessian, starting from ``init``; the Cholesky diagonals are bounded by
    ``√min_variance``. The returned log-likelihood is recomputed with the numeric smoother.

    Parameters
    ----------
    observations : array [N, K+1, nx]
    actions : array [N, K, nu]
    R : array [nx, nx]
        Known measurement covariance.
    init : IdentifiedModel
    max_iterations : int
        IPOPT's ``max_iter`` (capped at 500: it needs tens).
    tolerance : float
        IPOPT's ``tol`` on the per-measurement objective.
    regularization : float
        Unused (the likelihood needs none); accepted for a uniform signature.
    """
    t0 = time.perf_counter()
    observations = np.asarray(observations, dtype=float)
    actions = np.asarray(actions, dtype=float)
    N, K, nu = actions.shape
    nx = observations.shape[2]
    lay = theta_layout(nx, nu)
    solver = _solver(nx, nu, K, N, _noise_key(R, nx), min(int(max_iterations), 500), float(tolerance))
    Y, U = pack_data(observations, actions)
    p = np.concatenate([Y.reshape(-1, order="F"), U.reshape(-1, order="F")])
    x0 = pack_theta(init.A, init.B, init.c, init.Q, init.x1_mean, init.x1_cov, min_variance)
    lbx = np.full(lay.size, -np.inf)
    floor = np.sqrt(min_variance)
    lbx[lay.diag_LQ] = floor
    lbx[lay.diag_LP] = floor
    x0 = np.maximum(x0, lbx + 1e-3 * floor)  # strictly inside the bounds
    sol = solver(x0=x0, p=p, lbx=lbx)
    stats = solver.stats()
    A, B, c, Q, m1, P1 = unpack_theta(np.asarray(sol["x"]).reshape(-1), nx, nu)
    model = IdentifiedModel(
        A=A, B=B, c=c, Q=floor_eigenvalues(Q, min_variance), x1_mean=m1, x1_cov=floor_eigenvalues(P1, min_variance),
        method="latent-ipopt", n_iter=int(stats["iter_count"]), loglik=np.nan, history=np.zeros(0),
        converged=bool(stats["success"]), wall_time=0.0,
    )
    ll0 = model_loglik(init, R, observations, actions)  # init may come from other data
    ll = model_loglik(model, R, observations, actions)
    if not ll >= ll0:
        # A failed solve must not lose ground: fall back to the starting point.
        log.warning("IPOPT identification ended below its start (%s); keeping the start", stats["return_status"])
        model = init._replace(method="latent-ipopt", n_iter=model.n_iter, converged=False)
        ll = ll0
    return model._replace(loglik=ll, history=np.array([ll0, ll]), wall_time=time.perf_counter() - t0)
