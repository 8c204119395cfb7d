"""Yardsticks on the exact model: the noise-aware optimum ("oracle") and the noise-blind LQR (SPEC §10).

The oracle is the time-varying static feedback ``u_k = F_k x̃_k + e_k`` (the controller sees
``x̃ = x + ε``, ``ε ~ N(0, diag ϖ)``) that minimises the *expected* cost-to-go on the exact
linear point mass. Its expected cost is a closed-form moment propagation,

    m_{k+1} = (A + B F_k) m_k + B e_k + c,
    P_{k+1} = (A + B F_k) P_k (A + B F_k)ᵀ + B (Σ_k + F_k diag(ϖ) F_kᵀ) Bᵀ,
    E Y_k  = (m_k − x*)ᵀQx(m_k − x*) + tr Qx P_k + (F_k m_k + e_k − u*)ᵀQu(·) + tr Qu(F_k P_k F_kᵀ + Σ_k + F_k diag(ϖ) F_kᵀ),

minimised over ``(F, e)`` by IPOPT with the exact Hessian. On the default task it costs 256.5 /
225.1 from the two training starts with 72 % success, within 0.1 % of LQG (Kalman filter + LQR),
so no causal policy does better there; the noise-blind LQR costs 272.9 / 241.5 with 0.1 %.
Its gains fall from 4.9 to 0.6 over the horizon: it stops amplifying the measurement noise.
:func:`emgps_casadi.dynamics.exact.exact_model` gives the same system as a fitted-model stand-in.
"""

from __future__ import annotations

import time
from functools import lru_cache
from typing import NamedTuple

import casadi as ca
import numpy as np

from ..config import Task
from ..controllers import LinearGaussianController
from ..tasks import exact_linear_model
from ..numerics import symmetrise
from ..trajopt.lqr import finite_horizon_lqr
from ..trajopt.moment_hessian import moment_nlp
from ..errors import check_positive


class ReferenceController(NamedTuple):
    """A yardstick controller and what it is expected to cost on the exact model."""

    name: str
    controller: LinearGaussianController
    expected_cost: float
    """``E[Σ_k Y_k]`` on the exact model under the task's measurement noise (closed form)."""
    info: dict
    """IPOPT's status, iterations and time (the oracle), empty for the LQR."""


def initial_state_moments(task: Task, condition: int) -> tuple[np.ndarray, np.ndarray]:
    """Return the mean and covariance of the true ``x_1`` of a condition (``noise.mode = "initial"`` included)."""
    m1, P1 = task.initial_moments(condition)
    if task.noise.mode == "initial":
        P1 = P1 + task.noise.variance * np.eye(P1.shape[0])
    return m1, P1


def measurement_variances(task: Task, nx: int = 4) -> np.ndarray:
    """Return ϖ [nx]: the variance of the noise on the states a controller acts on (0 in ``"initial"`` mode)."""
    v = task.noise.variance if task.noise.mode == "measurement" else 0.0
    return np.full(nx, float(v))


def _step_sx(nx: int, nu: int):
    """One step of the moment propagation: ``(m, P, J, F_k, e_k, par_k) -> (m', P', J + E Y_k)``."""
    m, P, J = ca.SX.sym("m", nx), ca.SX.sym("P", nx, nx), ca.SX.sym("J")
    F, e = ca.SX.sym("F", nu, nx), ca.SX.sym("e", nu)
    A, B, c = ca.SX.sym("A", nx, nx), ca.SX.sym("B", nx, nu), ca.SX.sym("c", nx)
    Qx, Qu = ca.SX.sym("Qx", nx, nx), ca.SX.sym("Qu", nu, nu)
    xs, us = ca.SX.sym("xs", nx), ca.SX.sym("us", nu)
    noise, Sig = ca.SX.sym("measurement_variance", nx), ca.SX.sym("Sigma", nu, nu)
    Su = Sig + F @ ca.diag(noise) @ F.T  # the action noise of feedback on x̃ (SPEC §7b)
    mu = F @ m + e
    dx, du = m - xs, mu - us
    EY = ca.bilin(Qx, dx, dx) + ca.trace(Qx @ P) + ca.bilin(Qu, du, du) + ca.trace(Qu @ (F @ P @ F.T + Su))
    Acl = A + B @ F
    m_next = Acl @ m + B @ e + c
    P_next = Acl @ P @ Acl.T + B @ Su @ B.T
    P_next = symmetrise(P_next)
    par = ca.vertcat(*(ca.vec(v) for v in (A, B, c, Qx, Qu, xs, us, noise, Sig)))
    f = ca.Function("moment_step", [m, P, J, ca.vec(F), e, par], [m_next, P_next, J + EY], {"cse": True})
    return f, par.numel()


class _OracleNLP:
    """IPOPT over ``col_k(vec F_k, e_k)`` for one shape; built once and reused."""

    def __init__(self, K: int, nx: int, nu: int):
        self.K, self.nx, self.nu = K, nx, nu
        t0 = time.perf_counter()
        step, n_par = _step_sx(nx, nu)
        self.n_par = n_par
        # the exact Hessian from the moment recursion's second-order adjoint; the same iterates
        try:
            self._nlp = moment_nlp("oracle", step, n_par, K, nx, nu, {"tol": 1e-12, "max_iter": 500})
        except RuntimeError as err:
            raise RuntimeError(f"exact-model optimum (IPOPT): building the NLP failed at K={K}: {err}") from err
        self.solver, self.cost, self.hessian, self._hess_lag = self._nlp
        self.build_seconds = time.perf_counter() - t0

    def pack(self, controller: LinearGaussianController) -> np.ndarray:
        cols = [np.concatenate([controller.F[k].reshape(-1, order="F"), controller.e[k]]) for k in range(self.K)]
        return np.concatenate(cols)

    def unpack(self, x: np.ndarray, chol: np.ndarray) -> LinearGaussianController:
        nF = self.nu * self.nx
        X = np.asarray(x, float).reshape(self.K, nF + self.nu)
        F = X[:, :nF].reshape(self.K, self.nx, self.nu).transpose(0, 2, 1)
        return LinearGaussianController(F=F, e=X[:, nF:].copy(), chol=chol)


@lru_cache(maxsize=8)
def _oracle_nlp(K: int, nx: int, nu: int) -> _OracleNLP:
    return _OracleNLP(K, nx, nu)


def _parameters(task: Task, condition: int, action_cov: np.ndarray, measurement_variance: np.ndarray) -> np.ndarray:
    A, B, c = exact_linear_model(task)
    cost = task.make_cost()
    K = task.horizon
    col = np.concatenate([A.reshape(-1, order="F"), B.reshape(-1, order="F"), c, cost.Qx.reshape(-1, order="F"),
                          cost.Qu.reshape(-1, order="F"), cost.x_target, cost.u_target, measurement_variance])
    par = np.stack([np.concatenate([col, action_cov[k].reshape(-1, order="F")]) for k in range(K)], axis=1)
    m1, P1 = initial_state_moments(task, condition)
    return np.concatenate([par.reshape(-1, order="F"), m1, P1.reshape(-1, order="F")])


def _action_chol(K: int, nu: int, controller_variance: float) -> np.ndarray:
    check_positive("controller_variance", controller_variance)
    return np.broadcast_to(np.sqrt(controller_variance) * np.eye(nu), (K, nu, nu)).copy()


def expected_cost(task: Task, controller: LinearGaussianController, condition: int = 0,
                  measurement_variance=None) -> float:
    """Return the closed-form ``E[Σ_k Y_k]`` of ``controller`` (acting on ``x̃``) on the exact model of ``task``."""
    nlp = _oracle_nlp(task.horizon, controller.nx, controller.nu)
    noise = measurement_variances(task, controller.nx) if measurement_variance is None else \
        np.broadcast_to(np.asarray(measurement_variance, float), (controller.nx,))
    p = _parameters(task, condition, controller.cov, noise)
    return float(nlp.cost(nlp.pack(controller), p))


def exact_model_optimum(task: Task, condition: int = 0, controller_variance: float = 1e-4,
                        start: LinearGaussianController | None = None) -> ReferenceController:
    """Return the oracle of ``task`` and ``condition``: the static feedback on ``x̃`` of least expected cost.

    ``controller_variance`` is the executed exploration ``Σ_k`` (default ``chol_floor²`` of EM, so
    learned controllers are compared at the same noise); ``start`` is IPOPT's initial guess
    (default: the noise-blind LQR). The problem is non-convex in ``F``; from the LQR start IPOPT
    converges in about 35 iterations on the default task. Solves from the default start are
    cached per ``(task, condition, controller_variance)``: every loop and study asks for the same ones.
    """
    if start is None:
        return _optimum_from_lqr(task, int(condition), float(controller_variance))
    return _solve_optimum(task, condition, controller_variance, start)


@lru_cache(maxsize=64)
def _optimum_from_lqr(task: Task, condition: int, controller_variance: float) -> ReferenceController:
    return _solve_optimum(task, condition, controller_variance, noise_blind_lqr(task, condition, controller_variance).controller)


def _solve_optimum(task: Task, condition: int, controller_variance: float, start: LinearGaussianController):
    nx, nu = len(task.cost.x_target), len(task.cost.u_target)
    K = task.horizon
    chol = _action_chol(K, nu, controller_variance)
    nlp = _oracle_nlp(K, nx, nu)
    p = _parameters(task, condition, np.einsum("kji,kjl->kil", chol, chol), measurement_variances(task, nx))
    t0 = time.perf_counter()
    try:
        sol = nlp.solver(x0=nlp.pack(start), p=p)
    except RuntimeError as err:
        raise RuntimeError(f"exact-model optimum (IPOPT) failed for condition {condition} at K={K}: {err}") from err
    st = nlp.solver.stats()
    info = {"status": st["return_status"], "success": bool(st["success"]), "iterations": int(st["iter_count"]),
            "seconds": time.perf_counter() - t0, "build_seconds": nlp.build_seconds}
    if not st["success"]:
        raise RuntimeError(f"the exact-model optimum did not converge for condition {condition} at K={K}: "
                           f"IPOPT says {st['return_status']}")
    return ReferenceController("oracle", nlp.unpack(np.asarray(sol["x"]).ravel(), chol), float(sol["f"]), info)


def noise_blind_lqr(task: Task, condition: int = 0, controller_variance: float = 1e-4) -> ReferenceController:
    """Return the finite-horizon LQR of the exact model (which ignores ϖ) and its expected cost under ϖ."""
    A, B, c = exact_linear_model(task)
    ctl = finite_horizon_lqr(A, B, c, task.make_cost(), task.horizon, variance=controller_variance)
    return ReferenceController("lqr", ctl, expected_cost(task, ctl, condition), {})
