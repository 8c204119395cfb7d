"""KL-constrained LQR on time-varying linear-Gaussian dynamics (SPEC §8; GPS's ``traj_opt_lqr_python``).

Problem: ``min_p E_p[Σ_k Y_k]`` subject to ``KL(p ‖ p̄) ≤ ε``, with ``p`` and ``p̄`` linear-Gaussian
controllers on ``x_{k+1} = A_k x_k + B_k u_k + c_k + w_k``, ``w_k ~ N(0, W_k)``. For a dual
variable ``η`` the Lagrangian divided by ``η`` is ``E_p[Y/η − log p̄(u|x)] − H(p)``: a maximum-entropy
LQR on the augmented cost

    C̃_k = C_k/η + [[K̄ᵀP̄K̄, −K̄ᵀP̄], [−P̄K̄, P̄]],   c̃_k = c_k/η + [K̄ᵀP̄k̄; −P̄k̄],   P̄ = Σ̄⁻¹,

(``Y_k = ½ yᵀC_k y + c_kᵀ y + const`` with ``y = [x; u]``), whose backward Riccati pass gives
``F_k = −Quu⁻¹Qux``, ``e_k = −Quu⁻¹qu``, ``Σ_k = Quu⁻¹``. ``η`` is found by bracketing on the
KL of the new controller from ``p̄`` under the new controller's own state marginals.

Failures the GPS code base is known for are bounded and recorded here, never raised from deep
inside: a ``Quu`` that is not positive definite raises ``η`` (up to ``ETA_MAX``), and the
search stops after ``max_iterations`` with its outcome in :attr:`KLLQRResult.status`.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from ..controllers import LinearGaussianController
from ..costs import QuadraticCost
from ..numerics import symmetrise
from ..errors import NumericalError, UsageError, check_positive, finite_array

ETA_MIN, ETA_MAX = 1e-8, 1e16
DELTA0 = 1e-4
"""The first increment of ``η`` after a non-PD ``Quu`` (GPS's ``del0``); it doubles on each retry."""
STALE_BRACKET = 1e-3
"""A per-step bracket narrower than this (relative) whose step has not converged is reopened."""


def _snap_to_floor(eta):
    """Return ``eta``, or ``ETA_MIN`` where it is within a decade of it.

    The geometric step towards a lower bracket of ``ETA_MIN`` only creeps up on it (GPS's does
    too), so a bound that is not binding took the whole search to be found inactive, and from a
    start above η = 1 ended at ``max-iterations``; trying ``ETA_MIN`` itself decides it at once.
    """
    return np.where(eta < 10.0 * ETA_MIN, ETA_MIN, eta)


class KLLQRResult(NamedTuple):
    """The controller of one KL-constrained LQR solve and how the dual search ended."""

    controller: LinearGaussianController
    eta: float | np.ndarray
    """The dual variable (one per step [K] from :func:`kl_lqr_per_step`)."""
    kl: float | np.ndarray
    """``KL(p ‖ p̄)`` of the returned controller (0 without a previous controller; per step [K]
    from :func:`kl_lqr_per_step`)."""
    status: str
    """``"converged"`` (``|KL − ε| < tol·ε``), ``"inactive"`` (the bound holds at ``ETA_MIN``),
    ``"max-iterations"``, ``"unconstrained"`` (no ``p̄``) or ``"no-pd-solution"`` (``Quu`` stayed
    indefinite up to ``ETA_MAX``; the previous controller is returned)."""
    iterations: int


def _time_varying(M, K: int, ndim: int) -> np.ndarray:
    M = np.asarray(M, dtype=float)
    return np.broadcast_to(M, (K,) + M.shape) if M.ndim == ndim else M


def quadratic_cost_terms(cost: QuadraticCost) -> tuple[np.ndarray, np.ndarray]:
    """Return ``(C, c)`` with ``Y(x, u) = ½ yᵀ C y + cᵀ y + const``, ``y = [x; u]``."""
    nx, nu = cost.Qx.shape[0], cost.Qu.shape[0]
    C = np.zeros((nx + nu, nx + nu))
    C[:nx, :nx], C[nx:, nx:] = 2.0 * cost.Qx, 2.0 * cost.Qu
    c = -2.0 * np.concatenate([cost.Qx @ cost.x_target, cost.Qu @ cost.u_target])
    return C, c


class _Pass(NamedTuple):
    F: np.ndarray
    e: np.ndarray
    cov: np.ndarray


def backward_pass(A, B, c, C, cvec, prev: LinearGaussianController | None, eta: float) -> _Pass | None:
    """Return the maximum-entropy LQR controller of the augmented cost, or ``None`` if some ``Quu`` is not PD."""
    K, nx, nu = A.shape[0], A.shape[1], B.shape[2]
    V, v = np.zeros((nx, nx)), np.zeros(nx)
    F, e, cov = np.zeros((K, nu, nx)), np.zeros((K, nu)), np.zeros((K, nu, nu))
    for k in range(K - 1, -1, -1):
        Ct, ct = C[k] / eta, cvec[k] / eta
        if prev is not None:
            P = np.linalg.inv(prev.cov[k])
            Kb, kb = prev.F[k], prev.e[k]
            Ct = Ct + np.block([[Kb.T @ P @ Kb, -Kb.T @ P], [-P @ Kb, P]])
            ct = ct + np.concatenate([Kb.T @ P @ kb, -P @ kb])
        Fm = np.hstack([A[k], B[k]])
        Q = Ct + Fm.T @ V @ Fm
        q = ct + Fm.T @ (v + V @ c[k])
        Quu, Qux, qu = symmetrise(Q[nx:, nx:]), Q[nx:, :nx], q[nx:]
        try:
            L = np.linalg.cholesky(Quu)
        except np.linalg.LinAlgError:
            return None
        solve = lambda M: np.linalg.solve(L.T, np.linalg.solve(L, M))  # noqa: E731
        F[k], e[k] = -solve(Qux), -solve(qu)
        cov[k] = symmetrise(solve(np.eye(nu)))
        V = symmetrise(Q[:nx, :nx] + Qux.T @ F[k])
        v = q[:nx] + Qux.T @ e[k]
    return _Pass(F, e, cov)


def kl_per_step(A, B, c, W, new: LinearGaussianController, prev: LinearGaussianController, m1, P1) -> np.ndarray:
    """Return ``E_{x_k ~ p} KL(p(u|x_k) ‖ p̄(u|x_k))`` per step [K] under ``new``'s state marginals (each ≥ 0)."""
    nu = new.nu
    m, P = np.asarray(m1, float), np.asarray(P1, float)
    out = np.empty(new.K)
    for k in range(new.K):
        Pbar = np.linalg.inv(prev.cov[k])
        dF, de = new.F[k] - prev.F[k], new.e[k] - prev.e[k]
        dmu = dF @ m + de
        _, logdet_bar = np.linalg.slogdet(prev.cov[k])
        _, logdet = np.linalg.slogdet(new.cov[k])
        kl = 0.5 * (np.trace(Pbar @ new.cov[k]) + dmu @ Pbar @ dmu + np.trace(dF.T @ Pbar @ dF @ P)
                    - nu + logdet_bar - logdet)
        out[k] = max(kl, 0.0)
        Acl = A[k] + B[k] @ new.F[k]
        m = Acl @ m + B[k] @ new.e[k] + c[k]
        P = symmetrise(Acl @ P @ Acl.T + B[k] @ new.cov[k] @ B[k].T + W[k])
    return out


def kl_divergence(A, B, c, W, new: LinearGaussianController, prev: LinearGaussianController, m1, P1) -> float:
    """Return ``Σ_k E_{x_k ~ p} KL(p(u|x_k) ‖ p̄(u|x_k))`` under ``new``'s state marginals."""
    return float(np.sum(kl_per_step(A, B, c, W, new, prev, m1, P1)))


def _problem(A, B, c, W, cost):
    """Return ``(A, B, c, W, C, c_cost)`` time-major, the cost as its expansion in ``y = [x; u]``."""
    A = np.asarray(A, float)
    if A.ndim != 3:
        raise UsageError("A must be time-varying [K, nx, nx]; broadcast a time-invariant A first")
    K = A.shape[0]
    B, c, W = _time_varying(B, K, 2), _time_varying(c, K, 1), _time_varying(W, K, 2)
    C, cvec = quadratic_cost_terms(cost) if isinstance(cost, QuadraticCost) else (np.asarray(cost[0], float),
                                                                                 np.asarray(cost[1], float))
    return A, B, c, W, _time_varying(C, K, 2), _time_varying(cvec, K, 1)


def kl_lqr(A, B, c, W, cost, m1, P1, prev: LinearGaussianController | None = None,
           epsilon: float | None = None, eta0: float = 1.0, tol: float = 0.1, max_iterations: int = 50) -> KLLQRResult:
    """Return the controller minimising the expected cost subject to ``KL(p ‖ prev) ≤ epsilon``.

    Parameters
    ----------
    A, B, c, W : dynamics ``[K, nx, nx]``, ``[K, nx, nu]``, ``[K, nx]``, ``[K, nx, nx]`` (or time-invariant)
    cost : a :class:`QuadraticCost` for every step (the state after the last step carries none,
        SPEC §1), or its expansion ``(C [K, n, n], c [K, n])`` in ``y = [x; u]``, which may be
        indefinite (as a cost fitted to samples can be, GPS)
    m1, P1 : the initial-state moments (for the KL under the new controller's marginals)
    prev : ``p̄``; ``None`` gives the maximum-entropy LQR (``η = 1``, no constraint)
    epsilon : the KL bound (total over the horizon); required with ``prev``
    eta0 : the dual variable to start the search from (GPS: the previous iteration's)
    tol : stop when ``|KL − ε| < tol·ε``
    max_iterations : bound on the dual search

    The search is GPS's total-KL bracketing (the same ``η`` to rounding, SPEC §8), with two
    departures: a non-PD ``Quu`` also raises the lower bracket, so the bisection never returns
    below an ``η`` that failed (GPS's does, cycles, and can return an ``η`` that did not build its
    controller); and where GPS raises "Failed to find PD solution", this returns ``prev`` with the
    status ``"no-pd-solution"`` for the caller to record.
    """
    A, B, c, W, C, cvec = _problem(A, B, c, W, cost)
    if prev is None:
        res = backward_pass(A, B, c, C, cvec, None, 1.0)
        if res is None:
            raise UsageError("the cost is not convex in the action (Quu not positive definite) and there is no "
                             "previous controller to regularise it")
        return KLLQRResult(LinearGaussianController.from_covariance(*res, computed_by="LQR"), 1.0, 0.0, "unconstrained", 1)
    check_positive("epsilon", epsilon)  # the KL bound is required with a previous controller
    lo, hi = ETA_MIN, ETA_MAX
    eta = float(np.clip(eta0, ETA_MIN, ETA_MAX))
    best = None
    for it in range(1, max_iterations + 1):
        res = backward_pass(A, B, c, C, cvec, prev, eta)
        start, delta = eta, DELTA0
        while res is None and eta < ETA_MAX:  # Quu indefinite: more weight on p̄ (GPS: η0 + δ, δ doubling)
            lo = max(lo, eta)
            eta = min(ETA_MAX, start + delta)
            delta *= 2.0
            res = backward_pass(A, B, c, C, cvec, prev, eta)
        if res is None:
            return KLLQRResult(prev, eta, 0.0, "no-pd-solution", it)
        new = LinearGaussianController.from_covariance(*res, computed_by="KL-LQR")
        kl = kl_divergence(A, B, c, W, new, prev, m1, P1)
        best = KLLQRResult(new, eta, kl, "max-iterations", it)
        if abs(kl - epsilon) < tol * epsilon:
            return best._replace(status="converged")
        if kl < epsilon:
            if eta <= ETA_MIN * (1 + 1e-12):
                return best._replace(status="inactive")
            hi = eta
            eta = float(_snap_to_floor(max(np.sqrt(lo * hi), 0.1 * hi)))
        else:
            lo = eta
            eta = min(np.sqrt(lo * hi), 10.0 * lo)
    return best


def step_multiplier(predicted: float, actual: float, multiplier: float, low: float = 0.1, high: float = 10.0) -> float:
    """Return the next KL-step multiplier from the predicted and actual cost improvements (GPS's ``_set_new_mult``).

    The improvement model is quadratic in the step: the best multiplier given the ratio is
    ``pred / (2 (pred − act))``, clipped to ``[0.1, 5]`` per iteration and the result to
    ``[low, high]``. A step that did better than predicted grows the bound up to fivefold; one
    that made things worse (``act < 0``) shrinks it.
    """
    if not (np.isfinite(predicted) and np.isfinite(actual)):
        raise NumericalError(f"step_multiplier: the predicted and actual improvements must be finite, got {predicted}, {actual}")
    new = predicted / (2.0 * max(1e-4, predicted - actual))
    return float(np.clip(np.clip(new, 0.1, 5.0) * multiplier, low, high))


def backward_pass_per_step(A, B, c, C, cvec, prev: LinearGaussianController, eta: np.ndarray) -> _Pass | int:
    """Return the controller of the per-step problem (one ``η_k`` per step, GPS's ``cons_per_step``).

    The value function stays in cost units: at each step ``p(u|x) ∝ exp(−Q(x, u)/η_k) p̄(u|x)``,
    so ``Σ_k = (Quu/η_k + P̄_k)⁻¹``, ``F_k = −Σ_k (Qux/η_k − P̄_k F̄_k)``, ``e_k = −Σ_k (qu/η_k − P̄_k ē_k)``,
    and ``V_k`` is the expected cost-to-go of the new controller. If ``Quu/η_k + P̄_k`` is not
    positive definite at some step, that step's index is returned instead (the pass stops there).
    """
    K, nx, nu = A.shape[0], A.shape[1], B.shape[2]
    V, v = np.zeros((nx, nx)), np.zeros(nx)
    F, e, cov = np.zeros((K, nu, nx)), np.zeros((K, nu)), np.zeros((K, nu, nu))
    for k in range(K - 1, -1, -1):
        Fm = np.hstack([A[k], B[k]])
        Q = C[k] + Fm.T @ V @ Fm
        q = cvec[k] + Fm.T @ (v + V @ c[k])
        Quu, Qux, qu = symmetrise(Q[nx:, nx:]), Q[nx:, :nx], q[nx:]
        P = np.linalg.inv(prev.cov[k])
        M = symmetrise(Quu / eta[k] + P)
        try:
            L = np.linalg.cholesky(M)
        except np.linalg.LinAlgError:
            return k
        solve = lambda X: np.linalg.solve(L.T, np.linalg.solve(L, X))  # noqa: E731
        F[k] = -solve(Qux / eta[k] - P @ prev.F[k])
        e[k] = -solve(qu / eta[k] - P @ prev.e[k])
        cov[k] = symmetrise(solve(np.eye(nu)))
        Fk, ek = F[k], e[k]
        V = symmetrise(Q[:nx, :nx] + Qux.T @ Fk + Fk.T @ Qux + Fk.T @ Quu @ Fk)
        v = q[:nx] + Qux.T @ ek + Fk.T @ qu + Fk.T @ Quu @ ek
    return _Pass(F, e, cov)


def _per_step_pd_pass(A, B, c, C, cvec, prev, eta, floor):
    """Return ``(pass or None, η, floor)``: the backward pass, raising ``η_k`` only at a step whose ``Quu/η_k + P̄_k`` is not PD.

    GPS retries the failing step at ``η_k0 + δ_k`` with ``δ_k`` doubling from ``1e-4`` (its array
    aliasing makes the increment cumulative; ``η_k0 + δ_k`` is what its total-KL branch does and
    what the code intends). The failing ``η_k`` also becomes that step's ``floor``, which the
    dual search never goes back below (GPS does, and cycles).
    """
    eta, floor = eta.copy(), floor.copy()
    start, delta = eta.copy(), np.full(eta.shape, DELTA0)
    while True:
        res = backward_pass_per_step(A, B, c, C, cvec, prev, eta)
        if not isinstance(res, (int, np.integer)):
            return res, eta, floor
        k = int(res)
        floor[k] = max(floor[k], eta[k])
        if eta[k] >= ETA_MAX:
            return None, eta, floor
        eta[k] = min(ETA_MAX, start[k] + delta[k])
        delta[k] *= 2.0


def kl_lqr_per_step(A, B, c, W, cost, m1, P1, prev: LinearGaussianController, epsilon, eta0=1.0,
                    tol: float = 0.1, bracket_iterations: int = 50, secant_iterations: int = 200) -> KLLQRResult:
    """Return the controller with ``KL_k(p ‖ prev) ≤ ε_k`` at every step (PILQR's constraint), each ``η_k`` searched.

    ``epsilon`` is a scalar or [K]; the result's ``eta`` and ``kl`` are arrays [K]; ``status`` is
    ``"converged"`` when every step is within ``tol·ε_k`` or inactive (its bound holds at
    ``ETA_MIN``). The search follows GPS's ``traj_opt_lqr_python`` (``cons_per_step``) in two phases:

    1. up to ``bracket_iterations`` rounds of GPS's per-step geometric bracketing of ``η_k``, the
       steps side by side (GPS: 20 rounds);
    2. then, for the steps still off their bound, up to ``secant_iterations`` secant steps on
       ``log η_k`` against ``log(KL_k/ε_k)``, each step on its own (GPS: 200 Adam steps on ``η_k``
       with the gradient ``KL_k − ε_k`` at a fixed rate 0.005, which moves an ``η`` of order
       10–100 by about 1 in 200 steps).

    Departures from GPS, each measured in ``tests/test_kl_lqr.py`` against a rewrite of GPS's search
    (``tests/gps_reference.py``), which it agrees with to 1e-6 in ``η`` where both are run to
    convergence:

    - a non-PD ``Quu/η_k + P̄_k`` raises ``η_k`` at the failing step only (as GPS) and also that
      step's lower bracket (GPS cycles there), :func:`_per_step_pd_pass`;
    - a step within its tolerance is left where it is (GPS moves every step each round);
    - a bracket that has collapsed without converging is reopened: the steps are coupled through
      the state marginals and the value function, so an end set under earlier marginals can
      exclude the solution (on the point mass from GPS's ``init_pd`` with per-step bounds summing
      to 2, one step's bracket locked at ``η = 1`` with its KL 83× its bound);
    - the secant phase instead of Adam: with one concave step in a random 10-step system (48
      cases) it converges in 47 where GPS's search converges in 13.
    """
    A, B, c, W, C, cvec = _problem(A, B, c, W, cost)
    K = A.shape[0]
    eps = np.broadcast_to(finite_array("epsilon", epsilon), (K,)).copy()
    if np.any(eps <= 0):
        raise UsageError(f"epsilon: per-step KL bounds must be positive, got {epsilon!r}")
    for name, n in (("bracket_iterations", bracket_iterations), ("secant_iterations", secant_iterations)):
        if isinstance(n, bool) or int(n) != n or n < 0:
            raise UsageError(f"{name}: expected a non-negative integer, got {n!r}")
    eta = np.broadcast_to(np.clip(np.asarray(eta0, float), ETA_MIN, ETA_MAX), (K,)).copy()
    lo, hi = np.full(K, ETA_MIN), np.full(K, ETA_MAX)
    last = None
    result = None
    for it in range(1, bracket_iterations + secant_iterations + 1):
        res, eta, lo = _per_step_pd_pass(A, B, c, C, cvec, prev, eta, lo)
        if res is None:
            return KLLQRResult(prev, eta, np.zeros(K), "no-pd-solution", it)
        new = LinearGaussianController.from_covariance(*res, computed_by="per-step KL-LQR")
        kl = kl_per_step(A, B, c, W, new, prev, m1, P1)
        result = KLLQRResult(new, eta.copy(), kl, "max-iterations", it)
        inactive = (kl < eps) & (eta <= ETA_MIN * (1 + 1e-12))
        done = (np.abs(kl - eps) < tol * eps) | inactive
        if np.all(done):
            return result._replace(status="converged")
        if it <= bracket_iterations:
            small, big = (kl < eps) & ~done, (kl >= eps) & ~done
            stale = ~done & (hi <= lo * (1.0 + STALE_BRACKET))
            hi[stale & big], lo[stale & small] = ETA_MAX, ETA_MIN
            hi[small] = eta[small]
            eta[small] = _snap_to_floor(np.maximum(np.sqrt(lo[small] * hi[small]), 0.1 * hi[small]))
            lo[big] = eta[big]
            eta[big] = np.minimum(np.sqrt(lo[big] * hi[big]), 10.0 * lo[big])
        else:
            # secant steps on log η_k against log(KL_k/ε_k), each step on its own (the coupling is weak)
            g = np.log(np.maximum(kl, 1e-300) / eps)
            log_eta = np.log(eta)
            slope = np.full(K, -1.0)
            if last is not None:
                d = log_eta - last[0]
                moved = np.abs(d) > 1e-12
                slope[moved] = (g[moved] - last[1][moved]) / d[moved]
            slope = np.where(slope < -0.05, slope, -1.0)  # KL falls as η grows; else assume KL ∝ 1/η
            step = np.clip(-g / slope, -np.log(10.0), np.log(10.0))
            last = (log_eta, g)
            eta = np.where(done, eta, np.clip(np.exp(log_eta + step), ETA_MIN, ETA_MAX))
    return result
