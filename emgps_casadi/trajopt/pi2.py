"""PI²: reward-weighted update of a linear-Gaussian controller from samples (SPEC §8; GPS's ``traj_opt_pi2``).

Only the feed-forward term and the covariance move; the gains ``F_k`` are kept. Per step ``k``,
the rollouts' costs-to-go ``S_{i,k} = Σ_{τ≥k} Y_{i,τ}`` weight their feed-forward actions
``f_{i,k} = u_{i,k} − F_k x_{i,k}`` by ``p_i ∝ exp(−S_{i,k}/η_k)``, where the temperature ``η_k``
minimises the dual of the KL-constrained reward-weighted problem,

    g(η) = η ε + η log (1/N) Σ_i exp(−S_{i,k}/η),     η ≥ η_min,

so the weights' KL from uniform stays about ``ε`` (Chebotar et al. 2017). Then ``e_k = Σ p_i f_{i,k}``
and ``Σ_k = Σ p_i (f_{i,k} − e_k)(·)ᵀ``; with covariance damping ``c > 0`` the new covariance is a
scaled copy of the old, ``(tr(Σ_old⁻¹ Σ_k)/nu)^{1/c} Σ_old``, which keeps it from collapsing
onto a few samples (GPS's known NaN when it does).

Departures from GPS (SPEC §8): the dual is minimised by a bounded search over ``log η``
(:func:`temperature`) rather than L-BFGS-B from ``η = 10``: the dual depends on ``S/η`` only,
so a range set by the spread of ``S`` is scale-free where a fixed start is not; both find the
same ``η`` to their tolerances (SPEC §8's side-by-side check). When a step's new covariance is
not positive definite, GPS adds ``del0`` to that step's ``η`` and repeats the pass (which holds
only with a fixed ``η``: with the dual it re-optimises ``η`` and undoes the increase); here the
damped covariance (``c > 0``, the baselines' setting) is a positive multiple of the old one and
cannot fail, and with ``c = 0`` a weighted covariance that is not positive definite (weights on
fewer rollouts than actions) is an error.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from scipy.optimize import minimize_scalar

from ..controllers import LinearGaussianController
from ..numerics import symmetrise
from ..errors import UsageError, finite_array


class PI2Result(NamedTuple):
    """The updated controller and the per-step temperatures and weights' effective sample sizes."""

    controller: LinearGaussianController
    temperatures: np.ndarray
    """[K] ``η_k``."""
    effective_samples: np.ndarray
    """[K] ``1 / Σ p_i²`` of each step's weights (``N`` for uniform weights)."""


def temperature(S: np.ndarray, epsilon: float, eta_min: float = 1e-3) -> float:
    """Return the ``η ≥ eta_min`` minimising ``ηε + η log mean exp(−S/η)`` for costs-to-go ``S`` [N].

    A bounded search over ``log η`` in ``[max(eta_min, 1e-6 σ), 1e6 σ]``, ``σ`` the spread of ``S``
    (GPS: L-BFGS-B from ``η = 10``; see the module docstring).
    """
    s = np.asarray(S, float) - np.min(S)  # shifted: the dual changes by a constant, the minimiser not
    scale = max(float(np.std(s)), 1e-12)

    def dual(log_eta):
        eta = np.exp(log_eta)
        return eta * epsilon + eta * np.log(np.mean(np.exp(-s / eta)))

    lo, hi = np.log(max(eta_min, 1e-6 * scale)), np.log(1e6 * scale)
    if hi <= lo:
        return float(eta_min)
    res = minimize_scalar(dual, bounds=(lo, hi), method="bounded", options={"xatol": 1e-6})
    return float(max(eta_min, np.exp(res.x)))


def reward_weighted(ffw: np.ndarray, S: np.ndarray, eta: float, old_cov: np.ndarray, covariance_damping: float):
    """Return ``(e, Σ, weights)``: feed-forward actions ``ffw`` [N, nu] weighted by ``exp(−S/η)``, with damping."""
    w = np.exp(-(S - S.min()) / eta)
    w /= w.sum()
    e = w @ ffw
    d = ffw - e
    cov = symmetrise((w[:, None] * d).T @ d)
    if covariance_damping > 0:
        ratio = np.trace(np.linalg.solve(old_cov, cov)) / old_cov.shape[0]
        cov = max(ratio, 1e-12) ** (1.0 / covariance_damping) * old_cov
    return e, cov, w


def pi2_update(controller: LinearGaussianController, states: np.ndarray, actions: np.ndarray, costs: np.ndarray,
               epsilon: float = 1.0, covariance_damping: float = 2.0, eta_min: float = 1e-3) -> PI2Result:
    """Return the PI² update of ``controller`` from ``N`` of its rollouts.

    Parameters
    ----------
    controller : the controller that produced the rollouts (its gains are kept)
    states : [N, K(+1), nx] the states the controller acted on (measured ones, for a controller on x̃)
    actions : [N, K, nu]
    costs : [N, K] per-step costs ``Y_k``
    epsilon : the KL bound of each step's weights (GPS's ``kl_threshold``)
    covariance_damping : ``c`` above; 0 takes the weighted sample covariance as it is
    eta_min : the smallest temperature
    """
    X, U = finite_array("states", states), finite_array("actions", actions)
    Y = finite_array("costs", costs, ndim=2)
    N, K = Y.shape
    if U.shape[:2] != (N, K) or X.shape[0] != N or X.shape[1] < K:
        raise UsageError(f"states [N, K, nx], actions [N, K, nu] and costs [N, K] disagree: {X.shape}, {U.shape}, {Y.shape}")
    if N < 2:
        raise UsageError(f"PI² needs at least 2 rollouts, got {N}")
    nu = controller.nu
    S = np.cumsum(Y[:, ::-1], axis=1)[:, ::-1]  # cost-to-go from each step
    ffw = U - np.einsum("kux,nkx->nku", controller.F, X[:, :K])
    e = np.empty((K, nu))
    cov = np.empty((K, nu, nu))
    etas, ess = np.empty(K), np.empty(K)
    for k in range(K):
        eta = temperature(S[:, k], epsilon, eta_min)
        e[k], cov[k], w = reward_weighted(ffw[:, k], S[:, k], eta, controller.cov[k], covariance_damping)
        etas[k], ess[k] = eta, 1.0 / np.sum(w**2)
    new = LinearGaussianController.from_covariance(controller.F.copy(), e, cov, computed_by="PI²")
    return PI2Result(new, etas, ess)
