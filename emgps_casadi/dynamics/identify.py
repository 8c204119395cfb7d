"""Pooled, time-invariant identification of the state dynamics from noisy measurements (SPEC §2.5).

The measured states ``x̃_k = x_k + N(0, R)``, ``R = ϖ I`` known, feed a model
``x_{k+1} = A x_k + B u_k + c + w``, ``w ~ N(0, Q)``, ``x_1 ~ N(m1, P1)``, pooled over the time
steps and rollouts given. Methods:

- ``"naive"``: least squares of ``x̃_{k+1}`` on ``[x̃_k, u_k, 1]``, an errors-in-variables fit
  that stays biased however much data it gets;
- ``"bcls"``: the same normal equations with the known noise moments subtracted, including
  the ``u``–noise correlation that feedback on ``x̃`` creates;
- ``"latent-em"``: Shumway–Stoffer EM with the true states latent: the E-step is the Kalman
  smoother of :mod:`emgps_casadi.inference` over all rollouts at once, the M-step closed form;
- ``"latent-ipopt"``: the same Kalman likelihood maximised by IPOPT with exact derivatives
  (:mod:`emgps_casadi.dynamics.likelihood`).

The rollouts are smoothed with an LGSSM of horizon ``K + 1`` whose extra final transition
leads to an unobserved ``x_{K+2}``, so all of ``x̃_1 .. x̃_{K+1}`` are used and the posterior of
``x_1 .. x_{K+1}`` is unchanged.
"""

from __future__ import annotations

import time
from typing import NamedTuple

import numpy as np
from scipy import linalg as sla

from ..inference.kalman import kalman_smoother
from ..inference.lgssm import LGSSM
from .posterior import floor_eigenvalues


class IdentifiedModel(NamedTuple):
    """A pooled time-invariant model of the state dynamics and how it was found."""

    A: np.ndarray
    """[nx, nx]"""
    B: np.ndarray
    """[nx, nu]"""
    c: np.ndarray
    """[nx]"""
    Q: np.ndarray
    """[nx, nx]: process-noise covariance (symmetric PD)."""
    x1_mean: np.ndarray
    """[nx]: mean of the (true) initial state."""
    x1_cov: np.ndarray
    """[nx, nx]: covariance of the initial state (symmetric PD)."""
    method: str
    """The method that produced it."""
    n_iter: int
    """EM or IPOPT iterations (0 for the closed forms)."""
    loglik: float
    """Kalman log-likelihood of the measurements under the model, summed over rollouts."""
    history: np.ndarray
    """Log-likelihood per iteration (EM: every iteration; others: start and end)."""
    converged: bool
    """Whether the iteration met its tolerance (always ``True`` for the closed forms)."""
    wall_time: float
    """Seconds spent."""


class LatentStates(NamedTuple):
    """Smoothed true states of a batch of rollouts (covariances shared by all rollouts)."""

    means: np.ndarray
    """[N, K+1, nx]: ``E[x_k | x̃_1..x̃_{K+1}]``."""
    covs: np.ndarray
    """[K+1, nx, nx]: ``Cov(x_k | ·)``."""
    cross_covs: np.ndarray
    """[K, nx, nx]: ``Cov(x_{k+1}, x_k | ·)``."""
    loglik: np.ndarray
    """[N]: log-likelihood of each rollout's measurements."""


# -- smoothing ---------------------------------------------------------------------------------


def _per_step(arr, K: int, ndim: int) -> np.ndarray:
    arr = np.asarray(arr, dtype=float)
    return np.broadcast_to(arr, (K,) + arr.shape) if arr.ndim == ndim else arr


def identification_lgssm(A, B, c, Q, R, K: int) -> LGSSM:
    """Return the LGSSM of horizon ``K + 1`` that observes ``x̃_1 .. x̃_{K+1}`` (SPEC §2.5).

    Parameters
    ----------
    A : array [nx, nx] or [K, nx, nx]
    B : array [nx, nu] or [K, nx, nu]
    c : array [nx] or [K, nx]
    Q : array [nx, nx] or [K, nx, nx]
    R : array [nx, nx]
        The known measurement covariance (positive definite).
    K : int
        Number of transitions of the data.

    Returns
    -------
    LGSSM
        ``C = I``, ``d = 0``, ``S = 0``; transition ``K + 1`` repeats the last one and leads to an
        unobserved state, and its input must be passed as zeros.
    """
    A, B, c, Q = _per_step(A, K, 2), _per_step(B, K, 2), _per_step(c, K, 1), _per_step(Q, K, 2)
    nx, nu = B.shape[1], B.shape[2]

    def pad(a):
        return np.concatenate([a, a[-1:]], axis=0)

    return LGSSM(
        A=pad(A), b=pad(c), C=np.broadcast_to(np.eye(nx), (K + 1, nx, nx)), d=np.zeros((K + 1, nx)),
        Q=pad(Q), R=np.broadcast_to(R, (K + 1, nx, nx)), S=np.zeros((K + 1, nx, nx)), B=pad(B),
        D=np.zeros((K + 1, nx, nu)),
    )


def smooth_states(A, B, c, Q, x1_mean, x1_cov, R, observations, actions) -> LatentStates:
    """Return the smoothed true states of all rollouts under a (time-invariant or -varying) model.

    Calls :func:`emgps_casadi.inference.kalman_smoother` once for the whole batch.

    Parameters
    ----------
    A, B, c, Q : model arrays, per step ([K, ...]) or shared
    x1_mean : array [nx]
    x1_cov : array [nx, nx]
    R : array [nx, nx]
        Known measurement covariance.
    observations : array [N, K+1, nx]
    actions : array [N, K, nu]

    Returns
    -------
    LatentStates
    """
    N, K = actions.shape[:2]
    lgssm = identification_lgssm(A, B, c, Q, R, K)
    u = np.concatenate([actions, np.zeros((N, 1, actions.shape[2]))], axis=1)
    res = kalman_smoother(lgssm, observations, x1_mean, x1_cov, u=u)
    covs = np.asarray(res.covs)
    cross = np.asarray(res.cross_covs)
    # Covariances are shared across rollouts (same model and R); drop the batch axis and the
    # dummy state x_{K+2}.
    return LatentStates(
        means=np.asarray(res.means)[:, : K + 1], covs=covs[0, : K + 1], cross_covs=cross[0, :K],
        loglik=np.atleast_1d(res.loglik),
    )


def model_loglik(model: IdentifiedModel, R, observations, actions) -> float:
    """Return the Kalman log-likelihood of the measurements under ``model``, summed over rollouts."""
    st = smooth_states(model.A, model.B, model.c, model.Q, model.x1_mean, model.x1_cov, R, observations, actions)
    return float(st.loglik.sum())


# -- closed forms ------------------------------------------------------------------------------


def _regressors(x, u):
    """Return ``[x, u, 1]`` rows for all transitions, shape [N*K, nx+nu+1]."""
    N, K, _ = u.shape
    return np.concatenate([x.reshape(N * K, -1), u.reshape(N * K, -1), np.ones((N * K, 1))], axis=1)


def _solve_normal(Szz, Sxz, nxu: int, regularization: float):
    """Return ``Θ = Sxz Szz⁻¹`` with ``regularization`` on the ``[x, u]`` block (constant inputs)."""
    M = Szz.copy()
    M[:nxu, :nxu] += regularization * np.eye(nxu)
    try:
        return sla.solve(M.T, Sxz.T, check_finite=False).T
    except np.linalg.LinAlgError:
        return Sxz @ np.linalg.pinv(M)


def _x1_from_samples(x1, extra_cov, min_variance: float):
    mean = x1.mean(axis=0)
    d = x1 - mean
    cov = d.T @ d / x1.shape[0] + extra_cov
    return mean, floor_eigenvalues(cov, min_variance)


def _closed_form_result(A, B, c, Q, m1, P1, method, R, observations, actions, t0, with_loglik=True):
    model = IdentifiedModel(
        A=A, B=B, c=c, Q=Q, x1_mean=m1, x1_cov=P1, method=method, n_iter=0, loglik=np.nan,
        history=np.zeros(0), converged=True, wall_time=0.0,
    )
    ll = model_loglik(model, R, observations, actions) if with_loglik else np.nan
    return model._replace(loglik=ll, history=np.array([ll]), wall_time=time.perf_counter() - t0)


def naive_fit(observations, actions, R, min_variance=1e-6, regularization=1e-6, with_loglik=True) -> IdentifiedModel:
    """Return the least-squares fit on the measured states, ignoring their noise (SPEC §2.5).

    ``[A B c] = argmin Σ ‖x̃_{k+1} - A x̃_k - B u_k - c‖²``, ``Q`` the residual covariance,
    ``x1`` the moments of ``x̃_1``. Biased towards ``A = 0`` when ``Var(x) ≪ ϖ``.

    Parameters
    ----------
    observations : array [N, K+1, nx]
    actions : array [N, K, nu]
    R : array [nx, nx]
        Measurement covariance (used only for the reported log-likelihood; pass a PD matrix).
    min_variance, regularization : float
    with_loglik : bool
        Whether to compute the Kalman log-likelihood of the result (one smoother pass).

    Returns
    -------
    IdentifiedModel
    """
    t0 = time.perf_counter()
    N, K, nu = actions.shape
    nx = observations.shape[2]
    Z = _regressors(observations[:, :-1], actions)
    X1 = observations[:, 1:].reshape(N * K, nx)
    T = N * K
    Theta = _solve_normal(Z.T @ Z / T, X1.T @ Z / T, nx + nu, regularization)
    res = X1 - Z @ Theta.T
    Q = floor_eigenvalues(res.T @ res / T, min_variance)
    m1, P1 = _x1_from_samples(observations[:, 0], 0.0, min_variance)
    A, B, c = Theta[:, :nx], Theta[:, nx : nx + nu], Theta[:, -1]
    return _closed_form_result(A, B, c, Q, m1, P1, "naive", R, observations, actions, t0, with_loglik)


def feedback_gains(observations, actions, regularization=1e-6) -> np.ndarray:
    """Return the per-step regression of ``u_k`` on ``[x̃_k, 1]``: the controller's gains ``F_k``.

    A controller fed the measured state is ``u = F x̃ + e + noise``, so this regression is
    unbiased for ``F`` (its regressor *is* ``x̃``). With fewer rollouts than ``nx + 2`` the
    gains are pooled over time (one ``F``, per-step offsets).

    Returns
    -------
    array [K, nu, nx]
    """
    N, K, nu = actions.shape
    nx = observations.shape[2]
    x = observations[:, :-1]
    if N >= nx + 2:
        xc = x - x.mean(axis=0)
        uc = actions - actions.mean(axis=0)
        Sxx = np.einsum("nki,nkj->kij", xc, xc) + regularization * np.eye(nx)
        Sux = np.einsum("nki,nkj->kij", uc, xc)
        return np.swapaxes(np.linalg.solve(Sxx, np.swapaxes(Sux, 1, 2)), 1, 2)
    xc = (x - x.mean(axis=0)).reshape(-1, nx)
    uc = (actions - actions.mean(axis=0)).reshape(-1, nu)
    F = np.linalg.solve(xc.T @ xc + regularization * np.eye(nx), xc.T @ uc).T
    return np.broadcast_to(F, (K, nu, nx)).copy()


def bcls_fit(observations, actions, R, min_variance=1e-6, regularization=1e-6, with_loglik=True) -> IdentifiedModel:
    """Return the bias-compensated least-squares fit (SPEC §2.5, sysid-prototype-findings).

    The true-state normal equations ``E[x' zᵀ] = Θ E[z zᵀ]``, ``z = [x; u; 1]``, rewritten in
    measured moments: ``E[x̃ x̃ᵀ] - R`` for the state block, and ``E[x̃ uᵀ] - R F_kᵀ`` for the
    state–input block, because feedback on ``x̃`` correlates ``u_k`` with the noise ``ε_k``. The
    ``ε_k`` carried into ``x̃_{k+1}`` through ``B u_k`` cancels on the other side, so the
    corrected system ``S_x'z = Θ M`` is not symmetric. ``Q = E[r rᵀ] - R - A R Aᵀ`` from the
    residual ``r = w + ε' - A ε``, and ``P1 = Cov(x̃_1) - R``, both floored to stay PD.
    Consistent, but noisy at small samples and under strong feedback.

    Parameters and returns as :func:`naive_fit`.
    """
    t0 = time.perf_counter()
    N, K, nu = actions.shape
    nx = observations.shape[2]
    T = N * K
    Z = _regressors(observations[:, :-1], actions)
    X1 = observations[:, 1:].reshape(T, nx)
    F = feedback_gains(observations, actions, regularization)
    M = Z.T @ Z / T
    M[:nx, :nx] -= R
    M[:nx, nx : nx + nu] -= R @ F.mean(axis=0).T
    M[:nx, :nx] += regularization * np.eye(nx)
    Sxz = X1.T @ Z / T
    try:
        Theta = sla.solve(M.T, Sxz.T, check_finite=False).T
    except np.linalg.LinAlgError:
        Theta = Sxz @ np.linalg.pinv(M)
    A, B, c = Theta[:, :nx], Theta[:, nx : nx + nu], Theta[:, -1]
    res = X1 - Z @ Theta.T
    Q = floor_eigenvalues(res.T @ res / T - R - A @ R @ A.T, min_variance)
    m1, P1 = _x1_from_samples(observations[:, 0], -R, min_variance)
    return _closed_form_result(A, B, c, Q, m1, P1, "bcls", R, observations, actions, t0, with_loglik)


# -- EM ----------------------------------------------------------------------------------------


def em_mstep(states: LatentStates, actions, min_variance=1e-6, regularization=1e-6):
    """Return ``(A, B, c, Q, m1, P1)`` maximising the expected complete-data log-likelihood.

    Shumway–Stoffer with known inputs: ``Θ = [A B c] = S_x'z S_zz⁻¹`` from the smoothed
    moments (``E[x_k x_kᵀ] = m mᵀ + P_k``, ``E[x_{k+1} x_kᵀ] = m' mᵀ + P_{k+1,k}``), ``Q`` the
    expected residual covariance, ``m1``, ``P1`` the moments of the smoothed ``x_1``.

    Parameters
    ----------
    states : LatentStates
    actions : array [N, K, nu]
    """
    m = states.means
    N, K, nu = actions.shape
    nx = m.shape[2]
    T = N * K
    Z = _regressors(m[:, :-1], actions)
    X1 = m[:, 1:].reshape(T, nx)
    Szz = Z.T @ Z / T
    Szz[:nx, :nx] += states.covs[:K].sum(axis=0) * (N / T)
    Sxz = X1.T @ Z / T
    Sxz[:, :nx] += states.cross_covs.sum(axis=0) * (N / T)
    Sxx = X1.T @ X1 / T + states.covs[1:].sum(axis=0) * (N / T)
    Theta = _solve_normal(Szz, Sxz, nx + nu, regularization)
    # Q = E[(x' - Θz)(x' - Θz)ᵀ] at the maximiser Θ = Sxz Szz⁻¹.
    Q = floor_eigenvalues(Sxx - Theta @ Sxz.T - Sxz @ Theta.T + Theta @ Szz @ Theta.T, min_variance)
    m1, P1 = _x1_from_samples(m[:, 0], states.covs[0], min_variance)
    return Theta[:, :nx], Theta[:, nx : nx + nu], Theta[:, -1], Q, m1, P1


def em_fit(observations, actions, R, init: IdentifiedModel, max_iterations=3000, tolerance=2e-4,
           min_variance=1e-6, regularization=1e-6) -> IdentifiedModel:
    """Return the latent-state maximum-likelihood model found by EM (SPEC §2.5).

    Each iteration smooths all rollouts at once with the current model (one call of
    :func:`emgps_casadi.inference.kalman_smoother`) and applies :func:`em_mstep`. Stops when
    the log-likelihood gains less than ``tolerance`` nats. The history is the log-likelihood
    of every model visited; EM guarantees it does not decrease (up to the eigenvalue floor).

    Parameters
    ----------
    observations : array [N, K+1, nx]
    actions : array [N, K, nu]
    R : array [nx, nx]
        Known measurement covariance (positive definite).
    init : IdentifiedModel
        Starting point (e.g. :func:`naive_fit`, or the previous iteration's model).
    """
    t0 = time.perf_counter()
    params = (init.A, init.B, init.c, init.Q, init.x1_mean, init.x1_cov)
    history = []
    best = (-np.inf, params)
    converged = False
    for it in range(max_iterations + 1):
        states = smooth_states(*params, R, observations, actions)
        history.append(float(states.loglik.sum()))
        if history[-1] > best[0]:
            best = (history[-1], params)
        if it > 0 and history[-1] - history[-2] < tolerance:
            converged = True
            break
        if it == max_iterations:
            break
        params = em_mstep(states, actions, min_variance, regularization)
    # The eigenvalue floor can cost EM its monotonicity at the very end: keep the best model.
    ll, (A, B, c, Q, m1, P1) = best
    return IdentifiedModel(
        A=A, B=B, c=c, Q=Q, x1_mean=m1, x1_cov=P1, method="latent-em", n_iter=len(history) - 1,
        loglik=ll, history=np.asarray(history), converged=converged, wall_time=time.perf_counter() - t0,
    )


# -- dispatch ----------------------------------------------------------------------------------


def identify(observations, actions, settings, init: IdentifiedModel | None = None) -> IdentifiedModel:
    """Return the pooled time-invariant model of the state dynamics by ``settings.method``.

    Parameters
    ----------
    observations : array [N, K+1, nx]
        Measured states of all rollouts to pool (current iteration and buffer).
    actions : array [N, K, nu]
    settings : DynamicsSettings
    init : IdentifiedModel, optional
        Starting point of the iterative methods (default: the naive fit). Passing the previous
        iteration's model makes EM and IPOPT much faster.

    Returns
    -------
    IdentifiedModel

    Notes
    -----
    With ``ϖ = 0`` the states are observed exactly and every method reduces to the naive fit,
    which is then the maximum-likelihood estimate.
    """
    observations = np.asarray(observations, dtype=float)
    actions = np.asarray(actions, dtype=float)
    nx = observations.shape[2]
    s = settings
    if s.noise_free:
        # R = 0 would make the Kalman filter singular; the exact-state ML fit is the LS fit.
        R = s.min_variance * np.eye(nx)
        return naive_fit(observations, actions, R, s.min_variance, s.regularization)._replace(method=s.method)
    R = s.noise_cov(nx)
    kw = dict(min_variance=s.min_variance, regularization=s.regularization)
    if s.method == "naive":
        return naive_fit(observations, actions, R, **kw)
    if s.method == "bcls":
        return bcls_fit(observations, actions, R, **kw)
    if init is None:
        init = naive_fit(observations, actions, R, with_loglik=False, **kw)
    if s.method == "latent-em":
        return em_fit(observations, actions, R, init, s.max_iterations, s.tolerance, **kw)
    from .likelihood import ipopt_fit

    return ipopt_fit(observations, actions, R, init, max_iterations=s.max_iterations, tolerance=s.ipopt_tolerance, **kw)
