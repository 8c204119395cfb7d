"""The latent-state view of the measurements: the identified model, its smoother and likelihood (SPEC §2.5).

The measured states ``x̃_k = x_k + N(0, R)``, ``R = ϖ I`` known, follow a model
``x_{k+1} = A x_k + B u_k + c + w``, ``w ~ N(0, Q)``, ``x_1 ~ N(m1, P1)``. This module holds
the containers shared by the identification methods (:mod:`.identification`) and the fit
(:mod:`.fit`), the LGSSM that observes the rollouts, and the numeric smoother and likelihood
under a model. It imports no other identification module, so the dependencies run one way:
``latent`` ← ``likelihood`` ← ``identification`` ← ``fit``.

The rollouts are smoothed with an LGSSM of horizon ``K + 1`` whose extra final transition
leads to an unobserved ``x_{K+2}``, so all of ``x̃_1 .. x̃_{K+1}`` are used and the posterior of
``x_1 .. x_{K+1}`` is unchanged.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from ..inference.kalman import kalman_smoother
from ..inference.lgssm import LGSSM
from ..numerics import floor_eigenvalues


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
    """The method that actually produced these numbers: ``"naive"`` when the requested method
    reduced to it (``ϖ = 0``), the starting point's method after a failed IPOPT solve;
    ``events`` then says why."""
    n_iter: int
    """EM or IPOPT iterations run (0 for the closed forms), including those of a failed attempt."""
    loglik: float
    """Kalman log-likelihood of the measurements under the model, summed over rollouts."""
    history: np.ndarray
    """Log-likelihood per iteration (EM: every iteration; others: start and end)."""
    converged: bool
    """Whether the method met its own convergence criterion: EM's non-negative gain below
    ``tolerance``, IPOPT's return status; ``True`` for the closed forms."""
    wall_time: float
    """Seconds spent."""
    events: tuple = ()
    """What did not go to plan, one sentence each: pseudo-inverse fallbacks, a solver that
    stopped short, a fallback to the starting point, a method that reduced to another."""
    iteration_cap: int = 0
    """The iteration limit the iterative method ran under (0 for the closed forms)."""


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


def merge_events(events) -> tuple:
    """Return ``events`` in order with repeats merged (``"… (×n)"``): EM may hit one fallback every iteration."""
    counts: dict[str, int] = {}
    for e in events:
        counts[e] = counts.get(e, 0) + 1
    return tuple(e if n == 1 else f"{e} (×{n})" for e, n in counts.items())


def initial_sample_moments(x1, extra_cov, min_variance: float):
    """Return the mean and covariance of the initial states ``x1`` [N, nx] (biased), plus ``extra_cov``.

    ``extra_cov`` is the smoother's ``Cov(x_1 | data)`` for smoothed means, ``-R`` for measured
    states under known noise (BCLS), or 0; the covariance is floored at ``min_variance`` so it
    stays positive definite.
    """
    mean = x1.mean(axis=0)
    d = x1 - mean
    return mean, floor_eigenvalues(d.T @ d / x1.shape[0] + extra_cov, min_variance)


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


def pad_actions(actions) -> np.ndarray:
    """Return ``actions`` [N, K, nu] with the zero input of the dummy transition ``K + 1``, [N, K+1, nu]."""
    actions = np.asarray(actions, dtype=float)
    return np.concatenate([actions, np.zeros((actions.shape[0], 1, actions.shape[2]))], axis=1)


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
    K = actions.shape[1]
    lgssm = identification_lgssm(A, B, c, Q, R, K)
    res = kalman_smoother(lgssm, observations, x1_mean, x1_cov, u=pad_actions(actions))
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
