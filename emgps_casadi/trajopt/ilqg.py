"""Iterative yardsticks from a simulator's derivatives: noise-aware iLQG and noise-blind iLQR (SPEC §12).

Where a system has no exact linear model, §10's yardsticks become iterative. Repeat:
linearise the simulator along the current mean trajectory and expand the cost there; solve
the noise-aware static-feedback optimum on that time-varying linear model
(:func:`.noise_aware_lq.noise_aware_lq`: feedback on the noisy measurement, moments
propagated); roll the mean forward on the simulator (deterministic, no noise) with a line
search on the feedforward step; accept the step if the expected cost falls, until it stops
falling. On the linear model the mean plan does not depend on ϖ (it separates from the gains,
:mod:`.noise_aware_lq`), so the mean is rolled under the LQR of the same model, which holds it
on the plan; the noise-aware gains enter the expected cost and the controller returned, whose
noise-free mean is the final nominal (``e_k = ū_k − F_k x̄_k``). The expected cost of a controller is closed form on the linearisation along its own
noise-free mean, with the cost expanded to second order there (Monte-Carlo-free):

    J(F, e) = Σ_k ℓ(x̄_k, ū_k) + ½ tr(∇²ℓ_k Σ_{y,k}) + ℓ_K(x̄_K) + ½ tr(∇²ℓ_K P_K).

*Noise-blind iLQR* is the same loop with ``ϖ = 0`` in the planning; both are judged under the
true ``ϖ``. Box rows (SPEC §12): where the nominal action sits at a bound, that row of ``F_k``
is fixed to 0 and the action kept in the box (box-iLQR); without it the noise-aware solve plans
feedback the clipped actuator cannot give and can lose to the noise-blind one.

A *system* provides ``K, nx, nu, x0, lower, upper`` and three methods:
``rollout(policy) -> (X [K+1, nx], U [K, nu])`` (noise-free, ``U`` as applied, i.e. clipped),
``linearize(X, U) -> (A, B, c)`` and ``expand(X, U, hessian) -> (C, c, const, C_K, c_K, const_K)``
(absolute coordinates, ``y = [x; u]``). :class:`emgps_casadi.evaluation.reacher_yardsticks.ReacherPlant`
is the Reacher's.
"""

from __future__ import annotations

import time
from typing import Callable, NamedTuple

import numpy as np

from ..controllers import LinearGaussianController
from ..errors import UsageError, check_positive, finite_array
from .noise_aware_lq import LQProblem, lqr_controller, moments, noise_aware_lq

BOUND_TOLERANCE = 1e-9
"""An action within this of its bound counts as sitting at it (a clamped box row)."""


class ILQGResult(NamedTuple):
    """An iterative yardstick: the controller on ``x̃`` and what it is expected to cost."""

    controller: LinearGaussianController
    expected_cost: float
    """The closed-form expected cost under the true measurement noise, on the final linearisation."""
    planned_cost: float
    """The objective the loop minimised (under the planning noise: 0 for the noise-blind iLQR)."""
    states: np.ndarray
    """The noise-free mean trajectory ``[K+1, nx]``."""
    actions: np.ndarray
    """Its actions ``[K, nu]`` as applied (clipped)."""
    info: dict


def _variances(name: str, value, nx: int) -> np.ndarray:
    v = finite_array(name, value)
    if v.ndim == 0:
        v = np.full(nx, float(v))
    if v.shape != (nx,) or np.any(v < 0):
        raise UsageError(f"{name} must be a non-negative variance or {nx} of them, got {value!r}")
    return v


def _clamped(system, U: np.ndarray) -> np.ndarray:
    lo, hi = np.asarray(system.lower, float), np.asarray(system.upper, float)
    return (U <= lo + BOUND_TOLERANCE) | (U >= hi - BOUND_TOLERANCE)


def lq_problem(system, X, U, noise, controller_variance: float, hessian: str, clamped=None, box: bool = True) -> LQProblem:
    """The linear model and cost expansion along ``(X, U)`` as an :class:`LQProblem` (``m0 = x0``, ``P0 = 0``)."""
    A, B, c = system.linearize(X, U)
    C, q, k0, CK, qK, kK = system.expand(X, U, hessian)
    return LQProblem(A=A, B=B, c=c, cost_C=C, cost_c=q, cost_const=k0, final_C=CK, final_c=qK, final_const=kK,
                     m0=system.x0, noise=noise, action_cov=controller_variance,
                     clamped=(_clamped(system, U) if box else False) if clamped is None else clamped,
                     lower=system.lower, upper=system.upper)


def _feedback_policy(F, e, X, U, alpha: float) -> Callable:
    """``u_k(x) = ū_k + α (F_k x̄_k + e_k − ū_k) + F_k (x − x̄_k)``: α = 1 is ``F x + e`` itself."""
    def policy(k, x):
        return U[k] + alpha * (F[k] @ X[k] + e[k] - U[k]) + F[k] @ (x - X[k])
    return policy


def _check_system(system) -> None:
    for name in ("K", "nx", "nu", "x0", "lower", "upper", "rollout", "linearize", "expand"):
        if not hasattr(system, name):
            raise UsageError(f"system: missing attribute {name!r} (see emgps_casadi.trajopt.ilqg)")


def predicted_cost(system, controller: LinearGaussianController, noise, hessian: str = "exact") -> float:
    """The closed-form expected cost of ``controller`` on ``x̃`` under ``noise``, on the linearisation
    along its own noise-free mean (the loop's objective, and the yardsticks' prediction)."""
    _check_system(system)
    noise = _variances("noise", noise, system.nx)
    X, U = system.rollout(lambda k, x: controller.F[k] @ x + controller.e[k])
    F = np.asarray(controller.F)
    pr = lq_problem(system, X, U, noise, 1.0, hessian).replace(action_cov=controller.cov)
    return moments(pr, F, U - np.einsum("kij,kj->ki", F, X[:-1])).total


def ilqg(system, start, noise, plan_noise=None, controller_variance: float = 1e-6, max_iter: int = 100,
         tol: float = 1e-7, hessian: str = "gauss-newton", eval_hessian: str = "exact", box: bool = True) -> ILQGResult:
    """Run noise-aware iLQG (``plan_noise = noise``, the default) or noise-blind iLQR (``plan_noise = 0``).

    Parameters
    ----------
    system : see the module doc
    start : the initial nominal: open-loop actions ``[K, nu]``, or a policy ``(k, x) -> u`` rolled once
    noise : the true measurement noise variances ϖ (scalar or ``[nx]``), for ``expected_cost``
    plan_noise : ϖ in the planning (default ``noise``)
    controller_variance : the controller's ``Σ_k = controller_variance·I`` (small: the yardstick is deterministic)
    max_iter, tol : stop after ``max_iter`` accepted steps, or once a step lowers the objective by
        less than ``tol`` relative, or when no step of the line search lowers it
    hessian : the cost expansion the solve plans with (Gauss–Newton keeps it PSD, SPEC §12)
    eval_hessian : the one the expected cost is measured with (exact: second-order accurate)
    box : fix the rows of ``F`` to 0 where the nominal action sits at a bound (box-iLQR); ``False``
        plans as if the torques were unbounded (the comparison of SPEC §12)
    """
    _check_system(system)
    K, nx, nu = system.K, system.nx, system.nu
    noise = _variances("noise", noise, nx)
    plan = noise if plan_noise is None else _variances("plan_noise", plan_noise, nx)
    check_positive("controller_variance", controller_variance)
    if int(max_iter) != max_iter or max_iter < 0:
        raise UsageError(f"max_iter: must be a non-negative integer, got {max_iter!r}")
    if callable(start):
        X, U = system.rollout(start)
    else:
        U0 = finite_array("start", start, shape=(K, nu))  # not a policy: open-loop actions
        X, U = system.rollout(lambda k, x: U0[k])
    t0 = time.perf_counter()

    def objective(X, U, F):
        # the planning expansion here too: the solve's gains are optimal for it, so a step that
        # leaves the nominal alone cannot raise it (with the exact one it can, far from the target)
        pr = lq_problem(system, X, U, plan, controller_variance, hessian)
        return moments(pr, F, U - np.einsum("kij,kj->ki", F, X[:-1])).total

    F = np.zeros((K, nu, nx))
    J = objective(X, U, F)
    history, alphas, solve_seconds, clamped_counts = [J], [], [], []
    start_ctl = None
    converged = False
    it = 0
    while it < max_iter:
        pr = lq_problem(system, X, U, plan, controller_variance, hessian, box=box)
        sol = noise_aware_lq(pr, start=start_ctl)
        solve_seconds.append(sol.info["seconds"])
        clamped_counts.append(int(pr.clamped.sum()))
        Fn = np.asarray(sol.controller.F)
        # the mean moves on the simulator under the LQR of the same model: the mean plan is the
        # same for any ϖ (it separates from the gains), and the noise-aware gains are too weak to
        # hold a noise-free rollout on the plan (measured: steps of α ≈ 0.01 and a stall)
        lqr = lqr_controller(pr)
        best = None
        for alpha in 0.5 ** np.arange(10):
            Xa, Ua = system.rollout(_feedback_policy(lqr.F, lqr.e, X, U, alpha))
            if not (np.all(np.isfinite(Xa)) and np.all(np.isfinite(Ua))):
                continue
            Ja = objective(Xa, Ua, Fn)
            if Ja < J:
                best = (alpha, Xa, Ua, Ja)
                break
        if best is None:
            converged = True  # no step lowers the expected cost
            break
        it += 1
        alpha, X, U, Jn = best
        F = Fn
        alphas.append(float(alpha))
        history.append(Jn)
        # the next solve starts from these gains (box rows are zeroed there): the same local optimum
        start_ctl = LinearGaussianController.from_covariance(F, U - np.einsum("kij,kj->ki", F, X[:-1]),
                                                             pr.action_cov, computed_by="iLQG")
        done = J - Jn <= tol * max(1.0, abs(Jn))
        J = Jn
        if done:
            converged = True
            break
    e = U - np.einsum("kij,kj->ki", F, X[:-1])  # the controller's mean is the final nominal
    cov = np.broadcast_to(controller_variance * np.eye(nu), (K, nu, nu))
    ctl = LinearGaussianController.from_covariance(F, e, cov, computed_by="iLQG")
    pr_eval = lq_problem(system, X, U, noise, controller_variance, eval_hessian)
    expected = moments(pr_eval, F, e).total
    info = {"iterations": it, "converged": converged, "history": history, "alphas": alphas,
            "solve_seconds": solve_seconds, "clamped": clamped_counts, "seconds": time.perf_counter() - t0,
            "plan_noise": plan.tolist(), "noise": noise.tolist()}
    return ILQGResult(ctl, float(expected), float(J), X, U, info)
