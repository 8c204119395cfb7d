"""PILQR: per-step KL-constrained LQR on the fitted model, then PI² on the residual cost (SPEC §8).

Chebotar et al. (2017), GPS's ``traj_opt_pilqr``. The LQR step optimises what the fitted
linear-Gaussian model and the quadratic cost model predict; PI² corrects for what they miss:

1. per-step KL-LQR (:func:`~.kl_lqr.kl_lqr_per_step`) against the controller ``p̄`` that sampled
   gives ``F_k``, ``e_k^LQR``, ``Σ_k^LQR``;
2. each rollout's action noise ``η_{i,k} = U_kᵀ⁻¹(u_{i,k} − F̄_k x_{i,k} − ē_k)`` is replayed through
   ``p̄`` and the model's mean dynamics from the model's mean initial state ``m1``, as GPS's
   ``approximated_cost`` (from ``x0mu``, SPEC §8); the residual cost is the rollout's true cost
   minus that replay's cost model, ``R_{i,k} = Y_{i,k} − Ŷ_{i,k}``, so it holds what the model
   leaves out: the bias of its dynamics, the process noise and the spread of the initial state;
3. the PI² temperature of each step comes from the dual on the *total* costs-to-go (with PI²'s
   own KL bound), and PI²
   weights the re-synthesised feed-forward actions ``e_k^LQR + (Σ_k^LQR)^{½ᵀ} η_{i,k}`` by the
   *residual* costs-to-go at that temperature;
4. the result keeps the LQR's gains and takes the feed-forward and covariance from PI² (whose
   departures from GPS :mod:`.pi2` states).

If the model and the cost model are exact and the initial state is deterministic, the residual
is the same for every rollout, the weights are uniform and PILQR returns the KL-LQR step (up to
the sample mean of the noise).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from ..controllers import LinearGaussianController
from .kl_lqr import KLLQRResult, _time_varying, kl_lqr_per_step
from .pi2 import reward_weighted, temperature
from ..errors import UsageError, finite_array


class PILQRResult(NamedTuple):
    """The PILQR controller, its LQR step and the residual it corrected for."""

    controller: LinearGaussianController
    lqr: KLLQRResult
    residual: np.ndarray
    """[N, K] residual costs ``Y − Ŷ`` of the rollouts."""
    temperatures: np.ndarray
    """[K] the PI² temperatures (from the total costs-to-go)."""


def action_noise(prev: LinearGaussianController, states: np.ndarray, actions: np.ndarray) -> np.ndarray:
    """Return the standard-normal noise ``η`` [N, K, nu] with ``u_{i,k} = F̄_k x_{i,k} + ē_k + η_{i,k}ᵀ U_k``."""
    X, U = np.asarray(states, float), np.asarray(actions, float)
    noise = np.empty_like(U)
    for k in range(U.shape[1]):
        noise[:, k] = np.linalg.solve(prev.chol[k].T, (U[:, k] - X[:, k] @ prev.F[k].T - prev.e[k]).T).T
    return noise


def replayed_costs(A, B, c, prev: LinearGaussianController, states, actions, cost, m1) -> np.ndarray:
    """Return ``Ŷ`` [N, K]: each rollout's action noise replayed through ``prev`` and the model's mean dynamics.

    Every replay starts from ``m1``, the model's mean initial state (GPS's ``x0mu``, SPEC §8);
    an [N, nx] ``m1`` gives each rollout its own start. Neither the process noise nor the
    initial state's spread is replayed, so ``Y − Ŷ`` measures what the model does not explain.
    ``cost`` is the cost model: a :class:`QuadraticCost` or a cost's expansion
    (:class:`~emgps_casadi.costs.QuadraticExpansion`, SPEC §12).
    """
    X = np.asarray(states, float)
    noise = action_noise(prev, X, actions)
    N, K = noise.shape[:2]
    start = np.asarray(m1, float)
    if start.shape not in ((X.shape[2],), X[:, 0].shape):
        raise UsageError(f"m1: must be the mean initial state [{X.shape[2]}] (or one start per rollout "
                         f"[{N}, {X.shape[2]}]), got shape {start.shape}")
    x = np.broadcast_to(start, X[:, 0].shape).copy()
    out = np.empty((N, K))
    for k in range(K):
        u = x @ prev.F[k].T + prev.e[k] + noise[:, k] @ prev.chol[k]
        out[:, k] = cost.step_value(k, x, u)
        x = x @ A[k].T + u @ B[k].T + c[k]
    return out


def pilqr_update(A, B, c, W, cost, prev: LinearGaussianController, states, actions, costs,
                 epsilon, m1, P1, covariance_damping: float = 2.0, eta_min: float = 1e-3,
                 kl_reference: LinearGaussianController | None = None, eta0=1.0,
                 pi2_epsilon: float = 1.0, residual=None) -> PILQRResult:
    """Return the PILQR update of ``prev`` from its rollouts (see the module docstring).

    Parameters
    ----------
    A, B, c, W : the fitted dynamics (time-varying or time-invariant)
    cost : the quadratic cost model of every step: a :class:`QuadraticCost`, or a cost's expansion
        (:class:`~emgps_casadi.costs.QuadraticExpansion`)
    prev : the controller that produced the rollouts
    states, actions, costs : [N, K+1, nx], [N, K, nu], [N, K] (the states the controller acted on)
    epsilon : per-step KL bound(s) of the LQR step
    m1, P1 : initial-state moments for the LQR step's marginals; ``m1`` is also where the
        residual's replay starts (:func:`replayed_costs`)
    kl_reference : the controller the LQR step's KL is measured against (default ``prev``; the
        global policy's linearisation in PILQR-GPS, GPS's ``algorithm_mdgps_pilqr``)
    eta0 : the per-step dual variables to start the LQR step's search from (the previous ones)
    pi2_epsilon : the KL bound of PI²'s weights, which sets its temperatures (GPS's PI² ``kl_threshold``,
        1 by default). It is not the LQR step's bound: that one grows with the step multiplier, and
        once it reaches ``log N`` the weights may sit on one rollout and the covariance collapses.
    residual : [N, K] ``Y − Ŷ`` if the caller has it already (the step rule needs it first)
    """
    A = np.asarray(A, float)
    K = A.shape[0]
    B, c, W = _time_varying(B, K, 2), _time_varying(c, K, 1), _time_varying(W, K, 2)
    X, U = finite_array("states", states), finite_array("actions", actions)
    Y = finite_array("costs", costs, ndim=2)
    if Y.shape[1] != K or U.shape[:2] != Y.shape or X.shape[0] != Y.shape[0]:
        raise UsageError(f"states, actions and costs disagree with K = {K}: {X.shape}, {U.shape}, {Y.shape}")
    eps = np.broadcast_to(np.asarray(epsilon, float), (K,))
    lqr = kl_lqr_per_step(A, B, c, W, cost, m1, P1, prev if kl_reference is None else kl_reference, eps, eta0=eta0)
    q = lqr.controller
    R = Y - replayed_costs(A, B, c, prev, X, U, cost, m1) if residual is None else np.asarray(residual, float)
    if R.shape != Y.shape:
        raise UsageError(f"residual: must have shape {Y.shape} like costs, got {R.shape}")
    S_total = np.cumsum(Y[:, ::-1], axis=1)[:, ::-1]
    S_res = np.cumsum(R[:, ::-1], axis=1)[:, ::-1]
    nu = prev.nu
    e, cov, etas = np.empty((K, nu)), np.empty((K, nu, nu)), np.empty(K)
    noise = action_noise(prev, X, U)
    for k in range(K):
        ffw = q.e[k] + noise[:, k] @ q.chol[k]  # the rollouts' noise, re-synthesised around the LQR step
        etas[k] = temperature(S_total[:, k], pi2_epsilon, eta_min)
        e[k], cov[k], _ = reward_weighted(ffw, S_res[:, k], etas[k], q.cov[k], covariance_damping)
    new = LinearGaussianController.from_covariance(q.F.copy(), e, cov, computed_by="PILQR")
    return PILQRResult(new, lqr, R, etas)
