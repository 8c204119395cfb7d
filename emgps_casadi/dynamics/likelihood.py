"""The identification Kalman likelihood as a CasADi graph (SPEC §2.5); a pure graph builder.

``log p(x̃_1 .. x̃_{K+1} | A, B, c, Q, m1, P1)`` for ``N`` rollouts with known inputs and the
known measurement covariance ``R = diag(measurement_variance)``; it is the likelihood that
:func:`emgps_casadi.inference.kalman_smoother` computes numerically on the identification
LGSSM of :mod:`.latent`, and the generic graph :func:`emgps_casadi.inference.symbolic_lgssm_loglik`
symbolically (the tests check all three agree), written for exact first and second derivatives.
:func:`emgps_casadi.dynamics.identification.ipopt_fit` maximises it.

The parameters are ``θ = (vec A, vec B, c, vech L_Q, m1, vech L_P1)`` with ``Q = L_Q L_Qᵀ`` and
``P1 = L_P1 L_P1ᵀ`` lower-triangular Cholesky factors (``vec`` column-major, ``vech`` the
lower triangle row by row). Their diagonals are bounded below, which makes the factors
unique and the covariances positive definite.

Why not the generic LGSSM graph itself: it carries every rollout's mean through its SX step
function, so the exact Hessian IPOPT needs costs ten times more (point mass, ``N = 50``,
``K = 30``: 0.52 s against 0.048 s per Hessian, 21 s against 2.2 s per solve, same
iterates). Here the covariance recursion, which does not depend on the data, runs once in
small SX step functions, and the means of all rollouts move together as ``[nx, N]`` MX
matrices. The graph is built once per shape ``(nx, nu, K, N)`` and noise level, and cached.
"""

from __future__ import annotations

from functools import lru_cache
from typing import NamedTuple

import casadi as ca
import numpy as np

from ..inference import pack_sequences
from ..numerics import LOG_2PI, floor_eigenvalues, symmetrise
from ..errors import UsageError


class IdentificationLayout(NamedTuple):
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


def identification_layout(nx: int, nu: int) -> IdentificationLayout:
    """Return the layout of the identification parameters ``θ``."""
    nt = nx * (nx + 1) // 2
    sizes = [("A", nx * nx), ("B", nx * nu), ("c", nx), ("LQ", nt), ("m1", nx), ("LP", nt)]
    out, pos = {}, 0
    for name, n in sizes:
        out[name] = slice(pos, pos + n)
        pos += n
    rows, cols = np.tril_indices(nx)
    on_diag = np.flatnonzero(rows == cols)
    return IdentificationLayout(
        **out, size=pos, tril=(rows, cols), diag_LQ=out["LQ"].start + on_diag, diag_LP=out["LP"].start + on_diag
    )


def pack_theta(A, B, c, Q, x1_mean, x1_cov, min_variance: float = 1e-6) -> np.ndarray:
    """Return ``θ`` for a model (covariances floored at ``min_variance`` before factorising)."""
    nx, nu = np.shape(B)
    lay = identification_layout(nx, nu)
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
    lay = identification_layout(nx, nu)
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
def _kernels(nx: int, nu: int, measurement_variance: tuple):
    """Return the SX kernels ``unpack: θ -> (A, B, c, Q, m1, P1)`` and one covariance step.

    ``cov_step(P, A, Q) -> (G, S⁻¹, log det S, P_next)`` with ``S = P + R`` (``C = I``),
    ``G = P S⁻¹ = I - R S⁻¹``, ``P_{k|k} = P - P S⁻¹ P = R - R S⁻¹ R`` and
    ``P_next = A P_{k|k} Aᵀ + Q``. The covariances do not depend on the data. ``R = diag(measurement_variance)``
    is a constant of the kernel, and ``S`` is inverted through its Cholesky factor: both
    keep the kernel, and so the exact Hessian, small. Per-step kernels called ``K + 1``
    times build much faster than one flat SX function of the whole pass.
    """
    lay = identification_layout(nx, nu)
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
    r = np.asarray(measurement_variance, dtype=float)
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
    P_next = As @ symmetrise(Pf) @ As.T + Qs
    cov_step = ca.Function(
        "cov_step", [P, As, Qs], [G, Sinv, logdet, symmetrise(P_next)],
        ["P", "A", "Q"], ["G", "Sinv", "logdet", "P_next"],
    )
    return unpack, cov_step


def measurement_noise_key(R, nx: int) -> tuple:
    """Return ``diag(R)`` as a hashable tuple: the graphs are cached per measurement noise."""
    R = np.asarray(R, dtype=float)
    if R.shape != (nx, nx) or np.any(R != np.diag(np.diag(R))) or np.any(np.diag(R) <= 0):
        raise UsageError("the measurement covariance R must be diagonal with a positive diagonal (ϖ I)")
    return tuple(float(v) for v in np.diag(R))


@lru_cache(maxsize=16)
def _loglik_function(nx: int, nu: int, K: int, N: int, measurement_variance: tuple) -> ca.Function:
    unpack, cov_step = _kernels(nx, nu, measurement_variance)
    lay = identification_layout(nx, nu)
    theta = ca.MX.sym("theta", lay.size)
    Xm = ca.MX.sym("X_measured", nx, (K + 1) * N)
    U = ca.MX.sym("U", nu, K * N)
    A, B, c, Q, m1, P = unpack(theta)
    M = ca.repmat(m1, 1, N)
    C = ca.repmat(c, 1, N)
    ll = -0.5 * N * (K + 1) * nx * LOG_2PI
    for k in range(K + 1):
        G, Sinv, logdet, P_next = cov_step(P, A, Q)
        E = Xm[:, k * N : (k + 1) * N] - M
        ll = ll - 0.5 * (N * logdet + ca.sum1(ca.sum2(E * (Sinv @ E))))
        if k < K:
            # Measurement update, then prediction, of all rollouts' means at once.
            M = A @ (M + G @ E) + B @ U[:, k * N : (k + 1) * N] + C
            P = P_next
    return ca.Function("identification_loglik", [theta, Xm, U], [ll], ["theta", "X_measured", "U"], ["loglik"])


def identification_loglik_function(nx: int, nu: int, K: int, N: int, R) -> ca.Function:
    """Return the CasADi Function ``(θ, X̃, U) -> log-likelihood`` of ``N`` rollouts.

    Parameters
    ----------
    nx, nu, K, N : int
        State and input dimensions, transitions per rollout, rollouts.
    R : array [nx, nx]
        The known measurement covariance (diagonal, positive), a constant of the graph.

    Returns
    -------
    casadi.Function
        Inputs ``theta [size]``, ``X_measured [nx, (K+1)·N]`` (column ``k·N + n`` is ``x̃_{k+1}`` of
        rollout ``n``; see :func:`pack_identification_data`) and ``U [nu, K·N]``; output the summed
        log-likelihood ``-½ Σ_k [N (nx log 2π + log det S_k) + Σ_n ε_knᵀ S_k⁻¹ ε_kn]``. Built
        once per ``(nx, nu, K, N, R)`` and cached.
    """
    return _loglik_function(int(nx), int(nu), int(K), int(N), measurement_noise_key(R, nx))


def pack_identification_data(observations, actions):
    """Return ``(X̃ [nx, (K+1)·N], U [nu, K·N])``: the time-major columns the graph takes.

    The layout of every sequence graph of the package (:func:`emgps_casadi.inference.pack_sequences`).
    """
    return pack_sequences(observations), pack_sequences(actions)


def theta_lower_bounds(nx: int, nu: int, min_variance: float) -> np.ndarray:
    """Return the lower bounds of ``θ``: ``√min_variance`` on the Cholesky diagonals, else ``-∞``."""
    lay = identification_layout(nx, nu)
    lbx = np.full(lay.size, -np.inf)
    lbx[lay.diag_LQ] = lbx[lay.diag_LP] = np.sqrt(min_variance)
    return lbx


@lru_cache(maxsize=8)
def process_noise_log_prior_function(nx: int, nu: int) -> ca.Function:
    """Return ``(θ, a, b) -> −½ a log det Q − ½ b tr Q⁻¹``: an inverse-Wishart log prior on the pooled ``Q``.

    ``Q = L_Q L_Qᵀ`` is read from ``θ``; ``log det Q = 2 Σ log diag L_Q`` and ``tr Q⁻¹ = ‖L_Q⁻¹‖²_F``.
    ``a = b = 0`` is no prior. See :func:`process_noise_prior_coefficients`.
    """
    lay = identification_layout(nx, nu)
    th = ca.SX.sym("theta", lay.size)
    a, b = ca.SX.sym("a"), ca.SX.sym("b")
    L = ca.SX.zeros(nx, nx)
    for i, (r, c) in enumerate(zip(*lay.tril)):
        L[int(r), int(c)] = th[lay.LQ.start + i]
    Linv_T = _upper_inverse(L.T)  # (L_Qᵀ)⁻¹ = (L_Q⁻¹)ᵀ, the same Frobenius norm
    value = -0.5 * a * 2 * ca.sum1(ca.log(ca.diag(L))) - 0.5 * b * ca.sumsqr(Linv_T)
    return ca.Function("process_noise_log_prior", [th, a, b], [value], ["theta", "a", "b"], ["log_prior"])


def process_noise_prior_coefficients(strength: float, scale: float, nx: int) -> tuple[float, float]:
    """Return ``(a, b)`` of an inverse-Wishart prior ``IW(Q | ν ψ I, ν)`` on the process noise.

    ``log IW(Q | Ψ, ν) = −½ (ν + nx + 1) log det Q − ½ tr(Ψ Q⁻¹) + const``; with ``Ψ = ν ψ I`` its
    mode is ``ν ψ / (ν + nx + 1) I``. ``strength`` ``ν`` counts pseudo-transitions: with ``n`` pooled
    transitions of residual scatter ``S`` and the states observed exactly, the MAP is
    ``(S + ν ψ I) / (n + ν + nx + 1)``. ``strength = 0`` is no prior: ``(0, 0)``.
    """
    if strength == 0:
        return 0.0, 0.0
    return float(strength + nx + 1), float(strength * scale)


def process_noise_log_prior(Q, a: float, b: float) -> float:
    """NumPy twin of :func:`process_noise_log_prior_function` at a covariance ``Q``."""
    if a == 0 and b == 0:
        return 0.0
    Q = np.asarray(Q, dtype=float)
    _, logdet = np.linalg.slogdet(Q)
    return float(-0.5 * a * logdet - 0.5 * b * np.trace(np.linalg.inv(Q)))
