"""Kalman filter and RTS smoother with correlated noise, and the EM statistics (SPEC §4–§5).

The numeric reference of the E-step: pure NumPy functions over an :class:`LGSSM`.

Index convention: arrays of states have ``K + 1`` rows, ``x_1 .. x_{K+1}`` (array rows
``0 .. K``); measurements ``y_1 .. y_K`` have ``K`` rows. ``filtered_means[k]`` is
``E[x_k | y_1..y_k]`` for ``k < K`` and its last row is the one-step prediction of ``x_{K+1}``
(there is no ``y_{K+1}``); ``predicted_means[k]`` is ``E[x_k | y_1..y_{k-1}]``, so row 0 is
``m_1``. With several sequences (``y`` of shape ``[N, K, ny]``) every result array gets a
leading ``N`` axis and ``loglik`` is an array ``[N]``.

Covariances do not depend on the data, so they are computed once and shared by all
sequences; only the means are batched.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from scipy import linalg as sla
from scipy.linalg import lapack as _lapack

from ..numerics import LOG_2PI
from ..numerics import symmetrise
from .lgssm import LGSSM, TVLGModel, closed_loop_gamma, closed_loop_noise
from ..errors import NumericalError, UsageError, finite_array


class FilterResult(NamedTuple):
    """Output of :func:`kalman_filter` (shapes for one sequence; batched: leading ``N``)."""

    filtered_means: np.ndarray
    """[K+1, nx]: ``E[x_k | y_1..y_k]``; last row ``E[x_{K+1} | y_1..y_K]``."""
    filtered_covs: np.ndarray
    """[K+1, nx, nx]: the matching covariances."""
    predicted_means: np.ndarray
    """[K+1, nx]: ``E[x_k | y_1..y_{k-1}]``; row 0 is ``m_1``."""
    predicted_covs: np.ndarray
    """[K+1, nx, nx]: the matching covariances; row 0 is ``P_1``."""
    loglik: float | np.ndarray
    """Marginal log-likelihood ``log p(y_1..y_K)`` (float, or [N] when batched)."""


class SmootherResult(NamedTuple):
    """Output of :func:`kalman_smoother` (shapes for one sequence; batched: leading ``N``)."""

    filtered_means: np.ndarray
    """[K+1, nx], as in :class:`FilterResult`."""
    filtered_covs: np.ndarray
    """[K+1, nx, nx]."""
    predicted_means: np.ndarray
    """[K+1, nx]."""
    predicted_covs: np.ndarray
    """[K+1, nx, nx]."""
    means: np.ndarray
    """[K+1, nx]: smoothed means ``E[x_k | y_1..y_K]``."""
    covs: np.ndarray
    """[K+1, nx, nx]: smoothed covariances."""
    cross_covs: np.ndarray
    """[K, nx, nx]: lag-one ``Cov(x_{k+1}, x_k | y_1..y_K)``."""
    loglik: float | np.ndarray
    """Marginal log-likelihood (float, or [N] when batched)."""


class Moments(NamedTuple):
    """Smoothed second moments summed over sequences (SPEC §5, soc-em-math-notes §3).

    With ``ζ_k = [x_{k+1}; y_k]`` and ``z̄_k = [x_k; 1]`` (or ``[x_k; u_k; 1]`` when built with
    known inputs).
    """

    Phi: np.ndarray
    """[K, nx+ny, nx+ny]: ``Σ_n E[ζ_k ζ_kᵀ]``."""
    Psi: np.ndarray
    """[K, nx+ny, nz]: ``Σ_n E[ζ_k z̄_kᵀ]``, ``nz = nx+1`` (or ``nx+nu+1``)."""
    S: np.ndarray
    """[K, nz, nz]: ``Σ_n E[z̄_k z̄_kᵀ]``."""
    N: int
    """Number of sequences summed."""


def _chol(M: np.ndarray) -> np.ndarray:
    """Return the lower Cholesky factor of ``M``; raise ``LinAlgError`` if it is not PD.

    LAPACK is called directly: the small matrices here make the wrappers' overhead dominate.
    """
    L, info = _lapack.dpotrf(M, lower=1, clean=1)
    if info != 0:
        raise np.linalg.LinAlgError("matrix is not positive definite")
    return L


def _chol_solve(L: np.ndarray, B: np.ndarray) -> np.ndarray:
    """Return ``M⁻¹ B`` from the lower Cholesky factor ``L`` of ``M`` (``B`` 2-D)."""
    X, info = _lapack.dpotrs(L, B, lower=1)
    if info != 0:  # pragma: no cover - only on invalid arguments
        raise NumericalError(f"Cholesky solve: LAPACK dpotrs failed with info = {info}")
    return X


def _solve_psd(M: np.ndarray, B: np.ndarray) -> np.ndarray:
    """Return ``M⁻¹ B`` by a Cholesky solve, or the pseudo-inverse if ``M`` is singular."""
    try:
        return _chol_solve(_chol(M), B)
    except np.linalg.LinAlgError:
        # A singular predicted covariance (deterministic state directions): the RTS gain is then
        # defined through the pseudo-inverse, since range(Â P Âᵀ) ⊂ range(P_{k+1|k}).
        return sla.pinvh(M) @ B


def _prepare(lgssm: LGSSM, y, m1, P1, u):
    """Validate and broadcast the data; return ``(Y[N,K,ny], U[N,K,nu] | None, M1[N,nx], P1, batched)``."""
    if not isinstance(lgssm, LGSSM):
        raise TypeError(f"expected an LGSSM, got {type(lgssm).__name__}")
    K, nx, ny = lgssm.K, lgssm.nx, lgssm.ny
    y = finite_array("y", y)
    if y.ndim == 2:
        batched = False
        Y = y[None]
    elif y.ndim == 3:
        batched = True
        Y = y
    else:
        raise UsageError(f"y must have shape (K, ny) or (N, K, ny), got {y.shape}")
    if Y.shape[1:] != (K, ny):
        raise UsageError(f"y must have shape (K, ny) = {(K, ny)} (or (N, K, ny)), got {y.shape}")
    N = Y.shape[0]
    if lgssm.has_inputs:
        if u is None:
            raise UsageError(f"the LGSSM has known inputs (nu = {lgssm.nu}): pass u of shape (K, nu) or (N, K, nu)")
        u = finite_array("u", u)
        U = u[None] if u.ndim == 2 else u
        if U.ndim != 3 or U.shape[1:] != (K, lgssm.nu) or U.shape[0] not in (1, N):
            raise UsageError(f"u must have shape (K, nu) = {(K, lgssm.nu)} or (N, K, nu) with N = {N}, got {u.shape}")
        U = np.broadcast_to(U, (N, K, lgssm.nu))
    else:
        if u is not None:
            raise UsageError("u was given but the LGSSM has no input matrices B, D")
        U = None
    m1 = finite_array("m1", m1)
    if m1.shape == (nx,):
        M1 = np.broadcast_to(m1, (N, nx))
    elif m1.shape == (N, nx):
        M1 = m1
    else:
        raise UsageError(f"m1 must have shape ({nx},) or ({N}, {nx}), got {m1.shape}")
    P1 = finite_array("P1", P1, shape=(nx, nx))
    scale = max(1.0, float(np.max(np.abs(P1))))
    if np.max(np.abs(P1 - P1.T)) > 1e-9 * scale:
        raise UsageError("P1 is not symmetric")
    P1 = symmetrise(P1)
    if np.linalg.eigvalsh(P1)[0] < -1e-10 * scale:
        raise UsageError(f"P1 is not positive semi-definite (smallest eigenvalue {np.linalg.eigvalsh(P1)[0]:.3g})")
    return Y, U, M1, P1, batched


def _filter(lgssm: LGSSM, Y, U, M1, P1):
    """Run the filter of SPEC §4 on all sequences; covariances are shared, means batched."""
    K, nx, ny = lgssm.K, lgssm.nx, lgssm.ny
    N = Y.shape[0]
    I = np.eye(nx)
    mf = np.empty((N, K + 1, nx))
    mp = np.empty((N, K + 1, nx))
    Pf = np.empty((K + 1, nx, nx))
    Pp = np.empty((K + 1, nx, nx))
    Ahat = np.empty((K, nx, nx))
    Qhat = np.empty((K, nx, nx))
    loglik = np.zeros(N)
    m, P = np.array(M1, dtype=float), P1
    for k in range(K):
        A, C, R, S = lgssm.A[k], lgssm.C[k], lgssm.R[k], lgssm.S[k]
        mp[:, k], Pp[k] = m, P
        # Measurement residual with the known parts removed: y - d - D u.
        yk = Y[:, k] - lgssm.d[k]
        xk_in = np.broadcast_to(lgssm.b[k], (N, nx))
        if U is not None:
            yk = yk - U[:, k] @ lgssm.D[k].T
            xk_in = xk_in + U[:, k] @ lgssm.B[k].T
        eps = yk - m @ C.T
        s = symmetrise(C @ P @ C.T + R)
        Ls = _chol(s)  # s ⪰ R ≻ 0
        sol = _chol_solve(Ls, np.hstack([C @ P, eps.T]))
        G = sol[:, :nx].T
        m_f = m + eps @ G.T
        # Joseph form keeps P_{k|k} PSD under rounding (SPEC §4).
        IGC = I - G @ C
        P_f = symmetrise(IGC @ P @ IGC.T + G @ R @ G.T)
        logdet = 2.0 * np.sum(np.log(np.diag(Ls)))
        maha = np.sum(eps * sol[:, nx:].T, axis=1)
        loglik += -0.5 * (ny * LOG_2PI + logdet + maha)
        mf[:, k], Pf[k] = m_f, P_f
        # Decorrelated prediction (SPEC §4): E[w | v] = S R⁻¹ v.
        KS = _chol_solve(_chol(R), S.T).T
        Ah = A - KS @ C
        Qh = symmetrise(lgssm.Q[k] - KS @ S.T)
        Ahat[k], Qhat[k] = Ah, Qh
        m = m_f @ Ah.T + xk_in + yk @ KS.T
        P = symmetrise(Ah @ P_f @ Ah.T + Qh)
    mp[:, K], Pp[K] = m, P
    mf[:, K], Pf[K] = m, P
    return mf, Pf, mp, Pp, Ahat, Qhat, loglik


def _smooth(mf, Pf, mp, Pp, Ahat, Qhat):
    """Run the RTS pass of SPEC §4 backwards from the prediction of ``x_{K+1}``."""
    N, K1, nx = mf.shape
    K = K1 - 1
    I = np.eye(nx)
    ms = np.empty_like(mf)
    Ps = np.empty_like(Pf)
    cross = np.empty((K, nx, nx))
    ms[:, K], Ps[K] = mp[:, K], Pp[K]
    for k in range(K - 1, -1, -1):
        Ah = Ahat[k]
        J = _solve_psd(Pp[k + 1], Ah @ Pf[k]).T  # J_k = P_{k|k} Âᵀ P_{k+1|k}⁻¹
        ms[:, k] = mf[:, k] + (ms[:, k + 1] - mp[:, k + 1]) @ J.T
        # P_{k|k} - J P_{k+1|k} Jᵀ written as a Joseph form, so the result stays PSD.
        IJA = I - J @ Ah
        Ps[k] = symmetrise(IJA @ Pf[k] @ IJA.T + J @ Qhat[k] @ J.T + J @ Ps[k + 1] @ J.T)
        cross[k] = Ps[k + 1] @ J.T
    return ms, Ps, cross


def _unbatch(batched: bool, N: int, means: dict, covs: dict, loglik: np.ndarray) -> dict:
    out = {}
    for name, arr in means.items():
        out[name] = arr if batched else arr[0]
    for name, arr in covs.items():
        out[name] = np.broadcast_to(arr, (N,) + arr.shape).copy() if batched else arr
    out["loglik"] = loglik if batched else float(loglik[0])
    return out


def kalman_filter(lgssm: LGSSM, y, m1, P1, u=None) -> FilterResult:
    """Return the filtered and predicted moments and the log-likelihood (SPEC §4).

    Measurement update, then the decorrelated prediction ``Â = A - S R⁻¹ C``,
    ``m_{k+1|k} = Â m_{k|k} + B u + b + S R⁻¹ (y - D u - d)``, ``P_{k+1|k} = Â P Âᵀ + Q - S R⁻¹ Sᵀ``;
    ``L = -½ Σ_k [ny log 2π + log det s_k + ε_kᵀ s_k⁻¹ ε_k]``.

    Parameters
    ----------
    lgssm : LGSSM
    y : array [K, ny] or [N, K, ny]
        Measurements ``y_1 .. y_K`` (``N`` sequences).
    m1 : array [nx] or [N, nx]
        Mean of ``x_1``.
    P1 : array [nx, nx]
        Covariance of ``x_1`` (symmetric PSD).
    u : array [K, nu] or [N, K, nu], optional
        Known inputs; required if and only if ``lgssm`` has ``B``/``D``.

    Returns
    -------
    FilterResult
    """
    Y, U, M1, P1, batched = _prepare(lgssm, y, m1, P1, u)
    mf, Pf, mp, Pp, _, _, ll = _filter(lgssm, Y, U, M1, P1)
    out = _unbatch(
        batched, Y.shape[0], {"filtered_means": mf, "predicted_means": mp},
        {"filtered_covs": Pf, "predicted_covs": Pp}, ll,
    )
    return FilterResult(**out)


def kalman_smoother(lgssm: LGSSM, y, m1, P1, u=None) -> SmootherResult:
    """Return the RTS-smoothed moments of ``x_1 .. x_{K+1}`` and the filter's output (SPEC §4).

    ``J_k = P_{k|k} Âᵀ P_{k+1|k}⁻¹``, ``m_{k|K} = m_{k|k} + J_k (m_{k+1|K} - m_{k+1|k})``,
    ``P_{k|K} = P_{k|k} + J_k (P_{k+1|K} - P_{k+1|k}) J_kᵀ`` (in Joseph form) and
    ``Cov(x_{k+1}, x_k | Y) = P_{k+1|K} J_kᵀ``.

    Parameters
    ----------
    lgssm, y, m1, P1, u
        As in :func:`kalman_filter`.

    Returns
    -------
    SmootherResult
    """
    Y, U, M1, P1, batched = _prepare(lgssm, y, m1, P1, u)
    mf, Pf, mp, Pp, Ahat, Qhat, ll = _filter(lgssm, Y, U, M1, P1)
    ms, Ps, cross = _smooth(mf, Pf, mp, Pp, Ahat, Qhat)
    out = _unbatch(
        batched, Y.shape[0], {"filtered_means": mf, "predicted_means": mp, "means": ms},
        {"filtered_covs": Pf, "predicted_covs": Pp, "covs": Ps, "cross_covs": cross}, ll,
    )
    return SmootherResult(**out)


def expected_moments(result: SmootherResult, y, u=None) -> Moments:
    """Return the smoothed statistics ``Φ_k, Ψ_k, S_k`` of SPEC §5, summed over sequences.

    ``Φ_k = Σ_n E[ζζᵀ]``, ``Ψ_k = Σ_n E[ζ z̄ᵀ]``, ``S_k = Σ_n E[z̄ z̄ᵀ]`` with ``ζ_k = [x_{k+1}; y_k]``
    and ``z̄_k = [x_k; 1]``; ``y`` is observed, so only the state blocks carry covariances.

    Parameters
    ----------
    result : SmootherResult
        From :func:`kalman_smoother` (single or batched).
    y : array [K, ny] or [N, K, ny]
        The measurements the smoother conditioned on.
    u : array [K, nu] or [N, K, nu], optional
        Known inputs. If given, ``z̄_k = [x_k; u_k; 1]`` (for an M-step over ``[A, B, b]``, e.g.
        the latent-state identification of SPEC §2.5), and ``Ψ``, ``S`` widen accordingly.

    Returns
    -------
    Moments
    """
    means = np.asarray(result.means)
    covs = np.asarray(result.covs)
    cross = np.asarray(result.cross_covs)
    if means.ndim == 2:
        means, covs, cross = means[None], covs[None], cross[None]
    N, K1, nx = means.shape
    K = K1 - 1
    y = np.asarray(y, dtype=float)
    Y = y[None] if y.ndim == 2 else y
    if Y.ndim != 3 or Y.shape[:2] != (N, K):
        raise UsageError(f"y must have shape (N, K, ny) = ({N}, {K}, ny) to match the smoother result, got {y.shape}")
    ny = Y.shape[2]
    parts = [means[:, :K]]
    if u is not None:
        u = np.asarray(u, dtype=float)
        U = np.broadcast_to(u[None] if u.ndim == 2 else u, (N, K, u.shape[-1]))
        parts.append(U)
    parts.append(np.ones((N, K, 1)))
    zbar = np.concatenate(parts, axis=2)
    zeta = np.concatenate([means[:, 1:], Y], axis=2)
    nz = zbar.shape[2]
    Phi = np.einsum("nki,nkj->kij", zeta, zeta)
    Psi = np.einsum("nki,nkj->kij", zeta, zbar)
    S = np.einsum("nki,nkj->kij", zbar, zbar)
    Phi[:, :nx, :nx] += covs[:, 1:].sum(axis=0)
    Psi[:, :nx, :nx] += cross.sum(axis=0)
    S[:, :nx, :nx] += covs[:, :K].sum(axis=0)
    assert Phi.shape == (K, nx + ny, nx + ny) and S.shape == (K, nz, nz)
    return Moments(Phi=symmetrise(Phi), Psi=Psi, S=symmetrise(S), N=int(N))


def expected_loglik(model: TVLGModel, controller, moments: Moments, per_step: bool = False):
    """Return the expected complete-data log-likelihood ``𝓛(θ, θ^i)`` of SPEC §5.

    ``𝓛 = -½ Σ_k [N (nx+ny) log 2π + N log det Π_k + tr(Π_k⁻¹ W_k)]`` with
    ``W_k = Φ_k - Ψ_k Γ_kᵀ - Γ_k Ψ_kᵀ + Γ_k S_k Γ_kᵀ``, ``Γ_k = [[Ã, b̃], [C̃, d̃]]`` and
    ``Π_k = Σ^P_k + B^P Σ_k B^Pᵀ``: the expected log-density of ``x_2..x_{K+1}, y_1..y_K`` given
    ``x_1``. The constant is the Gaussian normalisation ``-½ N K (nx+ny) log 2π``; the
    θ-free ``x_1`` term is left out. This is the NumPy twin of the symbolic ``q_k`` kernel.

    Parameters
    ----------
    model : TVLGModel
    controller : LinearGaussianController
        The controller ``θ`` at which ``𝓛`` is evaluated.
    moments : Moments
        Smoothed statistics at ``θ^i`` (from :func:`expected_moments` without inputs).
    per_step : bool
        Return the K per-step terms instead of their sum.

    Returns
    -------
    float, or array [K] if ``per_step``
    """
    K, nx, ny = model.K, model.nx, model.ny
    if moments.Phi.shape != (K, nx + ny, nx + ny) or moments.S.shape != (K, nx + 1, nx + 1):
        raise UsageError(
            f"moments must have Phi [K, nx+ny, nx+ny] = {(K, nx + ny, nx + ny)} and S [K, nx+1, nx+1]; "
            f"got {moments.Phi.shape} and {moments.S.shape}"
        )
    Gamma = closed_loop_gamma(model, controller)
    Pi = closed_loop_noise(model, controller)
    Gt = np.swapaxes(Gamma, 1, 2)
    W = moments.Phi - moments.Psi @ Gt - Gamma @ np.swapaxes(moments.Psi, 1, 2) + Gamma @ moments.S @ Gt
    terms = np.empty(K)
    for k in range(K):
        try:
            Lp = _chol(Pi[k])
        except np.linalg.LinAlgError:
            raise NumericalError(f"expected log-likelihood: the closed-loop noise covariance Π[{k}] is not positive definite") from None
        logdet = 2.0 * np.sum(np.log(np.diag(Lp)))
        tr = np.trace(_chol_solve(Lp, W[k]))
        terms[k] = -0.5 * (moments.N * ((nx + ny) * LOG_2PI + logdet) + tr)
    return terms if per_step else float(terms.sum())
