"""The noise-aware static-feedback optimum on a time-varying linear model (SPEC §10, §12).

The general form of :mod:`.reference`'s exact-model optimum, for the Reacher's yardsticks
(SPEC §12): on ``x_{k+1} = A_k x_k + B_k u_k + c_k + w_k``, ``w_k ~ N(0, W_k)``, a controller
``u_k = F_k x̃_k + e_k + η_k`` acts on the measurement ``x̃_k = x_k + ε_k``, ``ε_k ~ N(0, D)``,
``D = diag ϖ``, ``η_k ~ N(0, Σ_k)``; the cost is a quadratic per step in ``y = [x; u]`` and one
in ``x_K`` at the end (absolute coordinates, the form of ``ReacherCost.expand_*``),

    J = Σ_{k<K} E[½ y_kᵀ C_k y_k + c_kᵀ y_k + κ_k] + E[½ x_Kᵀ C_K x_K + c_Kᵀ x_K + κ_K].

Its value is closed form (the moments ``m_k, P_k`` of the true state, :func:`moments`). In the
centred form ``u = F (x̃ − m) + a`` the mean ``m_k`` follows the mean actions ``a`` alone and
``P_k`` the gains ``F`` alone, so ``J = J_mean(a) + J_cov(F)`` exactly:

- ``J_mean`` is a deterministic LQ problem, the same for every ϖ: one Riccati pass (a primal
  active set over such passes for the box rows);
- ``J_cov`` is smooth and non-convex in ``F`` but convex in each ``F_k`` alone; with the other
  steps fixed its minimiser is LQR's gain shrunk where ``x̃`` is noise,
  ``F_k = −H_uu⁻¹ H_ux (I − D (P_k + D)⁺)`` (``H`` the Q-function of the cost-to-go
  ``S_{k+1}``). Exact block sweeps of this (``J`` never rises) take most of the way, then
  Newton's method in DDP form on the covariance system ``P_{k+1} = f_k(P_k, F_k)`` (exact
  second-order terms, O(K) per step) converges quadratically. Newton alone stalls far from the
  optimum: from the LQR gains on the Reacher its model is indefinite at the end of the reach.

At ``ϖ = 0`` every block minimiser is the greedy gain whatever ``P_k``: the optimum is the
finite-horizon LQR (:func:`lqr_controller`). Two slower checks give the same optimum: block
sweeps over ``(F, e)`` alone (``method="sweeps"``, linear convergence) and IPOPT on the exact
Hessian of the whole ``J(F, e)`` (``method="ipopt"``: the moment recursion's second-order adjoint,
:mod:`.moment_hessian`, one NLP built per shape ``(K, nx, nu)`` and cached). On the Reacher
(K = 50) the default takes 0.1–0.4 s, IPOPT 10–20 s.

Box rows (SPEC §12, box-iLQR): where ``clamped[k, i]`` the row ``F_k[i]`` is fixed to 0 and the
mean action ``e_k[i]`` stays in ``[lower, upper]``: feedback the clipped actuator cannot give
is not planned.
"""

from __future__ import annotations

import itertools
import time
from dataclasses import dataclass, field
from functools import lru_cache
from typing import NamedTuple

import casadi as ca
import numpy as np

from ..controllers import LinearGaussianController
from ..errors import UsageError, check_nonnegative, finite_array
from ..numerics import symmetrise
from ..casadi_buffers import BufferedCall
from .moment_hessian import moment_nlp

METHODS = ("newton", "sweeps", "ipopt")


# -- the problem ---------------------------------------------------------------------------------
def _array(name: str, value, shape: tuple) -> np.ndarray:
    a = finite_array(name, value)
    if a.shape != shape:
        try:
            a = np.broadcast_to(a, shape).copy()
        except ValueError:
            raise UsageError(f"{name} must have shape {shape} (or broadcast to it), got {np.shape(value)}") from None
    return a


def _symmetric(name: str, M: np.ndarray) -> np.ndarray:
    scale = max(1.0, float(np.abs(M).max(initial=0.0)))
    if not np.allclose(M, np.swapaxes(M, -1, -2), rtol=0, atol=1e-10 * scale):
        raise UsageError(f"{name} must be symmetric")
    return symmetrise(M)


def _check_psd(name: str, M: np.ndarray, strict: bool = False) -> None:
    """Raise UsageError naming the first step where ``M`` ([..., n, n]) is not PSD (PD if strict)."""
    stack = M.reshape((-1,) + M.shape[-2:])
    for k, S in enumerate(stack):
        if S.size == 0:
            continue
        w = np.linalg.eigvalsh(S)
        tol = 1e-12 * max(1.0, float(np.abs(w).max()))
        if (strict and w.min() <= tol) or (not strict and w.min() < -tol):
            where = f"{name}[{k}]" if M.ndim > 2 else name
            kind = "positive definite" if strict else "positive semidefinite"
            raise UsageError(f"{where} must be {kind} (smallest eigenvalue {w.min():.3g})")


@dataclass(frozen=True, eq=False)  # array fields: compare by identity
class LQProblem:
    """A time-varying linear model, a quadratic cost expansion and the noise (see the module doc).

    Parameters
    ----------
    A, B, c : the dynamics ``[K, nx, nx]``, ``[K, nx, nu]``, ``[K, nx]``
    cost_C, cost_c : the per-step cost in ``y = [x; u]``: ``[K, n, n]`` (symmetric), ``[K, n]``, ``n = nx + nu``
    final_C, final_c : the final cost in ``x_K``, ``[nx, nx]``, ``[nx]`` (zero by default)
    cost_const, final_const : the constants ``κ_k [K]`` and ``κ_K`` (only shift ``J``)
    m0, P0 : the true initial state's mean ``[nx]`` and covariance (PSD, zero by default)
    noise : the measurement noise variances ϖ ``[nx]`` (a scalar broadcasts)
    process_cov : ``W_k [K, nx, nx]`` (PSD, zero by default)
    action_cov : the executed action noise ``Σ_k [K, nu, nu]`` (PD; 1e-6 I by default)
    clamped : ``[K, nu]`` booleans, the box rows: ``F_k[i] = 0``, ``e_k[i] ∈ [lower, upper]``
    lower, upper : the bounds of the clamped rows' actions ``[K, nu]`` or ``[nu]`` (±inf by default)
    """

    A: np.ndarray
    B: np.ndarray
    c: np.ndarray
    cost_C: np.ndarray
    cost_c: np.ndarray
    m0: np.ndarray
    final_C: np.ndarray | None = None
    final_c: np.ndarray | None = None
    cost_const: np.ndarray | float = 0.0
    final_const: float = 0.0
    P0: np.ndarray | None = None
    noise: np.ndarray | float = 0.0
    process_cov: np.ndarray | None = None
    action_cov: np.ndarray | float = 1e-6
    clamped: np.ndarray | None = None
    lower: np.ndarray | float = -np.inf
    upper: np.ndarray | float = np.inf
    K: int = field(init=False)
    nx: int = field(init=False)
    nu: int = field(init=False)

    def __post_init__(self):
        A = np.asarray(self.A, dtype=float)
        B = np.asarray(self.B, dtype=float)
        if A.ndim != 3 or A.shape[1] != A.shape[2] or A.shape[0] < 1:
            raise UsageError(f"A must have shape (K, nx, nx) with K ≥ 1, got {A.shape}")
        K, nx = A.shape[:2]
        if B.ndim != 3 or B.shape[:2] != (K, nx):
            raise UsageError(f"B must have shape (K, nx, nu) = ({K}, {nx}, nu) to match A {A.shape}, got {B.shape}")
        nu = B.shape[2]
        n = nx + nu
        set_ = lambda name, v: object.__setattr__(self, name, v)  # noqa: E731
        set_("K", K), set_("nx", nx), set_("nu", nu)
        set_("A", _array("A", A, (K, nx, nx)))
        set_("B", _array("B", B, (K, nx, nu)))
        set_("c", _array("c", self.c, (K, nx)))
        set_("cost_C", _symmetric("cost_C", _array("cost_C", self.cost_C, (K, n, n))))
        set_("cost_c", _array("cost_c", self.cost_c, (K, n)))
        set_("cost_const", _array("cost_const", self.cost_const, (K,)))
        fC = np.zeros((nx, nx)) if self.final_C is None else self.final_C
        set_("final_C", _symmetric("final_C", _array("final_C", fC, (nx, nx))))
        set_("final_c", _array("final_c", np.zeros(nx) if self.final_c is None else self.final_c, (nx,)))
        set_("final_const", float(_array("final_const", self.final_const, ())))
        set_("m0", _array("m0", self.m0, (nx,)))
        P0 = _symmetric("P0", _array("P0", np.zeros((nx, nx)) if self.P0 is None else self.P0, (nx, nx)))
        _check_psd("P0", P0)
        set_("P0", P0)
        noise = _array("noise", self.noise, (nx,))
        if np.any(noise < 0):
            raise UsageError(f"noise: the measurement variances must be non-negative, got {noise.tolist()}")
        set_("noise", noise)
        W = np.zeros((K, nx, nx)) if self.process_cov is None else self.process_cov
        W = _symmetric("process_cov", _array("process_cov", W, (K, nx, nx)))
        _check_psd("process_cov", W)
        set_("process_cov", W)
        S = self.action_cov
        if np.ndim(S) == 0:
            S = float(_array("action_cov", S, ())) * np.eye(nu)
        S = _symmetric("action_cov", _array("action_cov", S, (K, nu, nu)))
        _check_psd("action_cov", S, strict=True)
        set_("action_cov", S)
        clamped = np.zeros((K, nu), bool) if self.clamped is None else np.asarray(self.clamped)
        if clamped.dtype != bool:
            raise UsageError(f"clamped must be booleans [K, nu], got dtype {clamped.dtype}")
        try:
            clamped = np.broadcast_to(clamped, (K, nu)).copy()
        except ValueError:
            raise UsageError(f"clamped must have shape ({K}, {nu}), got {np.shape(self.clamped)}") from None
        set_("clamped", clamped)
        lo = np.broadcast_to(np.asarray(self.lower, dtype=float), (K, nu)).copy() if np.ndim(self.lower) <= 2 else None
        hi = np.broadcast_to(np.asarray(self.upper, dtype=float), (K, nu)).copy() if np.ndim(self.upper) <= 2 else None
        if lo is None or hi is None or np.any(np.isnan(lo)) or np.any(np.isnan(hi)):
            raise UsageError("lower and upper must be [K, nu] or [nu] bounds without NaN")
        if np.any(lo > hi):
            raise UsageError("lower must not exceed upper")
        set_("lower", lo), set_("upper", hi)

    def replace(self, **changes) -> "LQProblem":
        """A copy with some fields replaced (checked again)."""
        fields = ("A", "B", "c", "cost_C", "cost_c", "m0", "final_C", "final_c", "cost_const", "final_const",
                  "P0", "noise", "process_cov", "action_cov", "clamped", "lower", "upper")
        unknown = set(changes) - set(fields)
        if unknown:
            raise UsageError(f"LQProblem.replace: unknown field(s) {sorted(unknown)}")
        return LQProblem(**{f: changes.get(f, getattr(self, f)) for f in fields})

    def check_convex(self) -> None:
        """Raise UsageError unless every ``C_k`` and ``C_K`` is PSD and every ``C_k[u, u]`` is PD."""
        _check_psd("cost_C", self.cost_C)
        _check_psd("cost_C[:, u, u]", self.cost_C[:, self.nx:, self.nx:], strict=True)
        _check_psd("final_C", self.final_C)


def _controller_arrays(problem: LQProblem, F, e) -> tuple[np.ndarray, np.ndarray]:
    K, nx, nu = problem.K, problem.nx, problem.nu
    return _array("F", F, (K, nu, nx)), _array("e", e, (K, nu))


# -- closed-form moments and expected cost -------------------------------------------------------
class Moments(NamedTuple):
    """The true state's moments under a controller and the expected cost per step."""

    m: np.ndarray
    """``[K+1, nx]`` state means."""
    P: np.ndarray
    """``[K+1, nx, nx]`` state covariances."""
    action_mean: np.ndarray
    """``[K, nu]`` mean actions ``F_k m_k + e_k``."""
    step_costs: np.ndarray
    """``[K+1]`` ``E ℓ_k`` and, last, ``E ℓ_K``."""

    @property
    def total(self) -> float:
        return float(self.step_costs.sum())


def moments(problem: LQProblem, F, e) -> Moments:
    """Propagate ``(m_k, P_k)`` under ``u_k = F_k x̃_k + e_k + η_k`` and return the expected costs (SPEC §10).

    ``m_{k+1} = A m + B (F m + e) + c``, ``P_{k+1} = [A B] Σ_y [A B]ᵀ + W`` with ``Σ_y`` the
    covariance of ``y = [x; u]``: ``[[P, P Fᵀ], [F P, F (P + D) Fᵀ + Σ]]``.
    """
    pr = problem
    F, e = _controller_arrays(pr, F, e)
    K, nx = pr.K, pr.nx
    D = np.diag(pr.noise)
    m, P = np.empty((K + 1, nx)), np.empty((K + 1, nx, nx))
    a = np.empty((K, pr.nu))
    J = np.empty(K + 1)
    m[0], P[0] = pr.m0, pr.P0
    for k in range(K):
        Fk, mk, Pk = F[k], m[k], P[k]
        a[k] = Fk @ mk + e[k]
        mu = np.concatenate([mk, a[k]])
        PF = Pk @ Fk.T
        Sy = np.block([[Pk, PF], [PF.T, Fk @ (Pk + D) @ Fk.T + pr.action_cov[k]]])
        C = pr.cost_C[k]
        J[k] = 0.5 * mu @ C @ mu + 0.5 * np.sum(C * Sy) + pr.cost_c[k] @ mu + pr.cost_const[k]
        G = np.hstack([pr.A[k], pr.B[k]])
        m[k + 1] = G @ mu + pr.c[k]
        P[k + 1] = symmetrise(G @ Sy @ G.T + pr.process_cov[k])
    C = pr.final_C
    J[K] = 0.5 * m[K] @ C @ m[K] + 0.5 * np.sum(C * P[K]) + pr.final_c @ m[K] + pr.final_const
    return Moments(m, P, a, J)


def expected_cost(problem: LQProblem, controller_or_F, e=None) -> float:
    """Return the closed-form expected cost ``J`` of a controller (or of ``F, e``) acting on ``x̃``.

    A :class:`LinearGaussianController` brings its own ``Σ_k``, which replaces ``action_cov``.
    """
    if isinstance(controller_or_F, LinearGaussianController):
        ctl = controller_or_F
        problem = problem.replace(action_cov=ctl.cov)
        return moments(problem, ctl.F, ctl.e).total
    if e is None:
        raise UsageError("expected_cost: give a LinearGaussianController, or both F and e")
    return moments(problem, controller_or_F, e).total


# -- the exact block minimiser -------------------------------------------------------------------
def _q_function(pr: LQProblem, k: int, S: np.ndarray, s: np.ndarray):
    """``H, h`` of ``Q_k(y) = ℓ_k(y) + E V_{k+1}(A x + B u + c + w)`` (constants dropped)."""
    G = np.hstack([pr.A[k], pr.B[k]])
    H = symmetrise(pr.cost_C[k] + G.T @ S @ G)
    h = pr.cost_c[k] + G.T @ (S @ pr.c[k] + s)
    return H, h


def _box_qp(H: np.ndarray, g: np.ndarray, boxed: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """``argmin ½ aᵀ H a + gᵀ a`` with ``a_i ∈ [lo_i, hi_i]`` on the ``boxed`` rows (H PD; exact by active sets)."""
    a = -np.linalg.solve(H, g)
    idx = np.flatnonzero(boxed & ((a < lo) | (a > hi)))
    if idx.size == 0:
        return a
    rows = np.flatnonzero(boxed & (np.isfinite(lo) | np.isfinite(hi)))
    if rows.size > 8:
        raise UsageError(f"at most 8 clamped rows per step are supported, got {rows.size}")
    best, best_val = None, np.inf
    # a convex QP: its optimum solves the equality problem of its own active set; try them all
    for choice in itertools.product((None, "lo", "hi"), repeat=rows.size):
        fixed = {int(i): (lo[i] if c == "lo" else hi[i]) for i, c in zip(rows, choice) if c is not None}
        if any(not np.isfinite(v) for v in fixed.values()):
            continue
        cand = np.zeros_like(a)
        f_idx = np.array(sorted(fixed), int)
        free = np.setdiff1d(np.arange(a.size), f_idx)
        cand[f_idx] = [fixed[i] for i in f_idx]
        if free.size:
            cand[free] = -np.linalg.solve(H[np.ix_(free, free)], g[free] + H[np.ix_(free, f_idx)] @ cand[f_idx])
        if np.any(boxed & ((cand < lo - 1e-12) | (cand > hi + 1e-12))):
            continue
        val = 0.5 * cand @ H @ cand + g @ cand
        if val < best_val:
            best, best_val = cand, val
    return np.clip(best, np.where(boxed, lo, -np.inf), np.where(boxed, hi, np.inf))


def _shrink(P: np.ndarray, D: np.ndarray) -> np.ndarray:
    """``I − D (P + D)⁺``: what of ``x̃ − m`` is the state (exact where ``P + D`` is singular: ``D``'s range lies in it)."""
    Z = P + D
    w, V = np.linalg.eigh(Z)
    tol = 1e-12 * max(1.0, float(w.max()))
    inv = np.where(w > tol, 1.0 / np.where(w > tol, w, 1.0), 0.0)
    return np.eye(P.shape[0]) - D @ (V * inv) @ V.T


def _block_minimiser(pr: LQProblem, k: int, H, h, m, P, D):
    """The exact ``(F_k, e_k)`` of least ``J`` with the other steps fixed (see the module doc)."""
    nx = pr.nx
    Huu, Hux = H[nx:, nx:], H[nx:, :nx]
    box = pr.clamped[k]
    a = _box_qp(Huu, Hux @ m + h[nx:], box, pr.lower[k], pr.upper[k])
    F = np.zeros((pr.nu, nx))
    free = ~box
    if free.any():
        Hff = Huu[np.ix_(free, free)]
        F[free] = -np.linalg.solve(Hff, Hux[free]) @ _shrink(P, D)
    return F, a - F @ m


def _value(H, h, F, e, nx):
    """``S, s`` of ``V_k(x) = E Q_k(x, F x̃ + e + η)`` (its quadratic and linear terms in the true ``x``)."""
    Hxx, Hxu, Huu = H[:nx, :nx], H[:nx, nx:], H[nx:, nx:]
    HxuF = Hxu @ F
    S = symmetrise(Hxx + HxuF + HxuF.T + F.T @ Huu @ F)
    s = h[:nx] + F.T @ h[nx:] + (Hxu + F.T @ Huu) @ e
    return S, s


def _evaluate_backward(pr: LQProblem, F, e):
    """The cost-to-go terms ``S_k, s_k`` (k = 0..K) of a fixed controller."""
    S, s = np.empty((pr.K + 1, pr.nx, pr.nx)), np.empty((pr.K + 1, pr.nx))
    S[pr.K], s[pr.K] = pr.final_C, pr.final_c
    for k in range(pr.K - 1, -1, -1):
        H, h = _q_function(pr, k, S[k + 1], s[k + 1])
        S[k], s[k] = _value(H, h, F[k], e[k], pr.nx)
    return S, s


def gradient(problem: LQProblem, F, e) -> tuple[np.ndarray, np.ndarray]:
    """Return ``(∂J/∂F [K, nu, nx], ∂J/∂e [K, nu])`` in closed form (the adjoint of the moments).

    With ``H, h`` from the cost-to-go of the controller itself and ``R = E[x x̃ᵀ]``,
    ``M = E[x̃ x̃ᵀ]``: ``∂J/∂F_k = H_uu (F M + e mᵀ) + H_ux R + h_u mᵀ``, ``∂J/∂e_k = H_uu (F m + e) + H_ux m + h_u``.
    """
    pr = problem
    F, e = _controller_arrays(pr, F, e)
    mom = moments(pr, F, e)
    S, s = _evaluate_backward(pr, F, e)
    D = np.diag(pr.noise)
    gF, ge = np.empty_like(F), np.empty_like(e)
    nx = pr.nx
    for k in range(pr.K):
        H, h = _q_function(pr, k, S[k + 1], s[k + 1])
        Huu, Hux, hu = H[nx:, nx:], H[nx:, :nx], h[nx:]
        m, P = mom.m[k], mom.P[k]
        R = P + np.outer(m, m)
        M = R + D
        gF[k] = Huu @ (F[k] @ M + np.outer(e[k], m)) + Hux @ R + np.outer(hu, m)
        ge[k] = Huu @ (F[k] @ m + e[k]) + Hux @ m + hu
    return gF, ge


class LQSolution(NamedTuple):
    """The noise-aware optimum: the controller, its expected cost and how it was found."""

    controller: LinearGaussianController
    expected_cost: float
    info: dict


def _sweeps(pr: LQProblem, F, e, tol: float, max_sweeps: int):
    """Alternating backward/forward exact block sweeps from ``(F, e)``; ``J`` never rises."""
    D = np.diag(pr.noise)
    K, nx = pr.K, pr.nx
    F, e = F.copy(), e.copy()
    mom = moments(pr, F, e)
    history = [mom.total]
    sweeps = 0
    converged = False
    while sweeps < max_sweeps:
        # backward: the past (hence m_k, P_k) is fixed while step k and its future change
        S, s = pr.final_C, pr.final_c
        Ss = [None] * (K + 1)
        Ss[K] = (S, s)
        for k in range(K - 1, -1, -1):
            H, h = _q_function(pr, k, S, s)
            F[k], e[k] = _block_minimiser(pr, k, H, h, mom.m[k], mom.P[k], D)
            S, s = _value(H, h, F[k], e[k], nx)
            Ss[k] = (S, s)
        sweeps += 1
        # forward: the future (hence S_{k+1}) is fixed while step k and its past change
        m, P = pr.m0.copy(), pr.P0.copy()
        for k in range(K):
            H, h = _q_function(pr, k, *Ss[k + 1])
            F[k], e[k] = _block_minimiser(pr, k, H, h, m, P, D)
            G = np.hstack([pr.A[k], pr.B[k]])
            Acl = pr.A[k] + pr.B[k] @ F[k]
            m = G @ np.concatenate([m, F[k] @ m + e[k]]) + pr.c[k]
            P = symmetrise(Acl @ P @ Acl.T + pr.B[k] @ (F[k] @ D @ F[k].T + pr.action_cov[k]) @ pr.B[k].T
                           + pr.process_cov[k])
        sweeps += 1
        mom = moments(pr, F, e)
        history.append(mom.total)
        if history[-2] - history[-1] <= tol * max(1.0, abs(history[-1])):
            converged = True
            break
    return F, e, mom.total, {"sweeps": sweeps, "converged": converged, "history": history}


# -- the exact method: the mean and the covariance parts separate -------------------------------
# In the centred form u = F (x̃ − m) + a the mean m_k follows a alone and P_k follows F alone, and
# E ℓ = ℓ(m, a) + ½ tr(C Σ_y): J = J_mean(a) + J_cov(F) exactly. J_mean is a deterministic LQ
# problem (a convex QP with the box rows); J_cov is smooth and non-convex, minimised by Newton's
# method in its DDP form on the covariance system P_{k+1} = f_k(P_k, F_k), O(K) per iteration.
def _fixed_riccati(pr: LQProblem, fixed: np.ndarray, values: np.ndarray):
    """The deterministic LQ optimum of the means with the entries ``fixed`` of ``a`` held at ``values``."""
    K, nx, nu = pr.K, pr.nx, pr.nu
    L, l = np.zeros((K, nu, nx)), np.zeros((K, nu))
    S, s = pr.final_C, pr.final_c
    for k in range(K - 1, -1, -1):
        H, h = _q_function(pr, k, S, s)
        r, f = ~fixed[k], fixed[k]
        l[k, f] = values[k, f]
        if r.any():
            Hrr = H[nx:, nx:][np.ix_(r, r)]
            L[k, r] = -np.linalg.solve(Hrr, H[nx:, :nx][r])
            l[k, r] = -np.linalg.solve(Hrr, H[nx:, nx:][np.ix_(r, f)] @ values[k, f] + h[nx:][r])
        S, s = _value(H, h, L[k], l[k], nx)
    m = pr.m0.copy()
    a = np.empty((K, nu))
    for k in range(K):
        a[k] = L[k] @ m + l[k]
        m = pr.A[k] @ m + pr.B[k] @ a[k] + pr.c[k]
    return a


def _mean_gradient(pr: LQProblem, a: np.ndarray):
    """``∂J_mean/∂a_k`` (the adjoint of the mean dynamics) and the means ``m [K+1, nx]``."""
    K, nx = pr.K, pr.nx
    m = np.empty((K + 1, nx))
    m[0] = pr.m0
    for k in range(K):
        m[k + 1] = pr.A[k] @ m[k] + pr.B[k] @ a[k] + pr.c[k]
    lam = pr.final_C @ m[K] + pr.final_c
    g = np.empty_like(a)
    for k in range(K - 1, -1, -1):
        d = pr.cost_C[k] @ np.concatenate([m[k], a[k]]) + pr.cost_c[k]
        g[k] = d[nx:] + pr.B[k].T @ lam
        lam = d[:nx] + pr.A[k].T @ lam
    return g, m


def _mean_part(pr: LQProblem, max_iter: int = 500) -> np.ndarray:
    """The mean actions ``a [K, nu]``: the convex QP of the means, box rows by a primal active set."""
    box = pr.clamped & (np.isfinite(pr.lower) | np.isfinite(pr.upper))
    fixed = np.zeros_like(box)
    a = _fixed_riccati(pr, fixed, np.zeros_like(pr.lower))
    if not box.any():
        return a
    lo, hi = np.where(box, pr.lower, -np.inf), np.where(box, pr.upper, np.inf)
    fixed = box & ((a <= lo) | (a >= hi))
    a = np.clip(a, lo, hi)  # feasible, with the clipped entries in the working set
    for _ in range(max_iter):
        target = _fixed_riccati(pr, fixed, a)
        p = target - a
        if np.abs(p).max() <= 1e-13 * max(1.0, np.abs(a).max()):
            g, _ = _mean_gradient(pr, a)
            # multipliers: at a lower bound the gradient must point up, at an upper one down
            wrong = fixed & (((a <= lo) & (g < -1e-12)) | ((a >= hi) & (g > 1e-12)))
            if not wrong.any():
                return a
            worst = np.unravel_index(np.argmax(np.where(wrong, np.abs(g), -1.0)), g.shape)
            fixed[worst] = False
            continue
        with np.errstate(divide="ignore", invalid="ignore"):
            steps = np.where(box & ~fixed & (p < 0), (lo - a) / p, np.inf)
            steps = np.minimum(steps, np.where(box & ~fixed & (p > 0), (hi - a) / p, np.inf))
        alpha = min(1.0, float(steps.min()))
        a = a + alpha * p
        if alpha < 1.0:
            block = np.unravel_index(np.argmin(steps), steps.shape)
            a[block] = lo[block] if p[block] < 0 else hi[block]
            fixed[block] = True
    raise RuntimeError("noise-aware LQ: the mean part's active-set method did not finish")


@lru_cache(maxsize=8)
def _cov_step(nx: int, nu: int) -> BufferedCall:
    """One step of the covariance system and its DDP expansion (exact second order):

    ``(vec P, vec F, par, V_P, V_PP) -> (vec P', ℓ, Q_P, Q_F, Q_PP, Q_FF, Q_FP)`` with
    ``ℓ = ½ tr(C Σ_y)``, ``P' = [A B] Σ_y [A B]ᵀ + W`` and ``Q = ℓ + V(P')`` expanded to second order.
    """
    n = nx + nu
    p, f = ca.SX.sym("P", nx * nx), ca.SX.sym("F", nu * nx)
    syms = dict(A=(nx, nx), B=(nx, nu), W=(nx, nx), C=(n, n), Sig=(nu, nu), noise=(nx, 1))
    v = {name: ca.SX.sym(name, *shape) for name, shape in syms.items()}
    Vp, Vpp = ca.SX.sym("Vp", nx * nx), ca.SX.sym("Vpp", nx * nx, nx * nx)
    P, F = ca.reshape(p, nx, nx), ca.reshape(f, nu, nx)
    PF = P @ F.T
    Sy = ca.blockcat([[P, PF], [PF.T, F @ (P + ca.diag(v["noise"])) @ F.T + v["Sig"]]])
    G = ca.horzcat(v["A"], v["B"])
    ell = 0.5 * ca.trace(v["C"] @ Sy)
    Pn = ca.vec(G @ Sy @ G.T + v["W"])
    z = ca.vertcat(p, f)
    Jz = ca.jacobian(Pn, z)
    grad = ca.gradient(ell, z) + Jz.T @ Vp
    hess = ca.hessian(ell + ca.dot(Vp, Pn), z)[0] + Jz.T @ Vpp @ Jz
    np_ = nx * nx
    par = ca.vertcat(*(ca.vec(v[name]) for name in syms))
    outs = [Pn, ell, grad[:np_], grad[np_:], hess[:np_, :np_], hess[np_:, np_:], hess[np_:, :np_]]
    fn = ca.Function("lq_cov_step", [p, f, par, Vp, Vpp], [ca.densify(o) for o in outs], {"cse": True})
    return BufferedCall(fn)


def _cov_parameters(pr: LQProblem) -> np.ndarray:
    parts = (pr.A, pr.B, pr.process_cov, pr.cost_C, pr.action_cov)
    return np.stack([np.concatenate([q[k].reshape(-1, order="F") for q in parts] + [pr.noise]) for k in range(pr.K)])


def _cov_forward(pr: LQProblem, F: np.ndarray, par: np.ndarray, step: BufferedCall):
    K, nx = pr.K, pr.nx
    P = np.empty((K + 1, nx, nx))
    P[0] = pr.P0
    J = 0.0
    zero_v, zero_vv = np.zeros(nx * nx), np.zeros((nx * nx, nx * nx))
    for k in range(K):
        Pn, ell, *_ = step(P[k], F[k], par[k], zero_v, zero_vv)
        P[k + 1] = symmetrise(Pn.reshape(nx, nx, order="F"))
        J += float(ell[0, 0])
    return P, J + 0.5 * float(np.sum(pr.final_C * P[K]))


def _cov_rollout(pr, F, P, kff, Kfb, alpha, par, step):
    """The forward pass of DDP: ``F_k ← F_k + α k_k + K_k vec(P_k' − P_k)`` on the free entries."""
    K, nx, nu = pr.K, pr.nx, pr.nu
    Fn = F.copy()
    Pk = pr.P0.copy()
    J = 0.0
    zero_v, zero_vv = np.zeros(nx * nx), np.zeros((nx * nx, nx * nx))
    for k in range(K):
        dF = alpha * kff[k] + Kfb[k] @ (Pk - P[k]).reshape(-1, order="F")
        Fn[k] = F[k] + dF.reshape(nu, nx, order="F")
        Pn, ell, *_ = step(Pk, Fn[k], par[k], zero_v, zero_vv)
        Pk = symmetrise(Pn.reshape(nx, nx, order="F"))
        J += float(ell[0, 0])
    return Fn, J + 0.5 * float(np.sum(pr.final_C * Pk))


def _cov_part(pr: LQProblem, F: np.ndarray, tol: float, max_iter: int):
    """Newton's method (DDP with the exact second-order terms) on ``J_cov(F)`` from ``F``."""
    K, nx, nu = pr.K, pr.nx, pr.nu
    step = _cov_step(nx, nu)
    par = _cov_parameters(pr)
    free = np.stack([np.tile(~pr.clamped[k], nx) for k in range(K)])  # the free entries of vec F_k
    F = F.copy()
    F[pr.clamped] = 0.0
    P, J = _cov_forward(pr, F, par, step)
    mu, history, it, converged = 1e-9, [J], 0, False
    nf, np_ = nu * nx, nx * nx
    while it < max_iter:
        it += 1
        # backward pass; a non-PD Q_FF raises the damping and starts again
        Vp, Vpp = 0.5 * pr.final_C.reshape(-1, order="F"), np.zeros((np_, np_))
        kff, Kfb = np.zeros((K, nf)), np.zeros((K, nf, np_))
        d1 = d2 = 0.0  # the model's decrease at step α: α d1 + ½ α² d2
        ok = True
        for k in range(K - 1, -1, -1):
            _, _, Qp, Qf, Qpp, Qff, Qfp = step(P[k], F[k], par[k], Vp, Vpp)
            Qp, Qf = Qp.ravel(), Qf.ravel()
            r = free[k]
            if r.any():
                Hrr = Qff[np.ix_(r, r)]
                Hrr = 0.5 * (Hrr + Hrr.T) + mu * max(1.0, np.abs(np.diag(Hrr)).max()) * np.eye(int(r.sum()))
                try:
                    Lc = np.linalg.cholesky(Hrr)
                except np.linalg.LinAlgError:
                    ok = False
                    break
                sol = -np.linalg.solve(Lc.T, np.linalg.solve(Lc, np.column_stack([Qf[r], Qfp[r]])))
                kff[k, r], Kfb[k, r] = sol[:, 0], sol[:, 1:]
            kk, KK = kff[k], Kfb[k]
            d1 += kk @ Qf
            d2 += kk @ Qff @ kk
            Vp = Qp + KK.T @ Qff @ kk + KK.T @ Qf + Qfp.T @ kk
            Vpp = Qpp + KK.T @ Qff @ KK + KK.T @ Qfp + Qfp.T @ KK
            Vpp = 0.5 * (Vpp + Vpp.T)
        if not ok:
            mu = max(mu * 10.0, 1e-6)
            if mu > 1e8:
                raise RuntimeError("noise-aware LQ: the covariance part's Newton step found no PD damping")
            continue
        if -(d1 + 0.5 * d2) <= tol * max(1.0, abs(J)):
            converged = True
            break
        accepted = False
        for alpha in 0.5 ** np.arange(16):
            Fn, Jn = _cov_rollout(pr, F, P, kff, Kfb, alpha, par, step)
            model = -(alpha * d1 + 0.5 * alpha**2 * d2)
            if J - Jn >= 0.1 * model and J - Jn > 0:
                accepted = True
                break
        if not accepted:
            mu = max(mu * 10.0, 1e-6)
            if mu > 1e8:
                break  # no step lowers J: stationary up to rounding
            continue
        F, J = Fn, Jn
        P, J = _cov_forward(pr, F, par, step)
        history.append(J)
        mu = max(mu / 10.0, 1e-9)
    return F, J, {"iterations": it, "converged": converged, "history": history}


def _cov_sweeps(pr: LQProblem, F: np.ndarray, rel_tol: float, max_pairs: int):
    """Exact block sweeps on ``J_cov`` alone: ``F_k = −H_uu⁻¹ H_ux (I − D (P_k + D)⁺)`` on the free rows.

    ``J_cov`` is convex in each ``F_k`` but not jointly; far from an optimum Newton's model is
    indefinite (measured on the Reacher: no progress from the LQR gains in 200 damped steps)
    while a sweep pair takes most of the way (0.0208 → 7e-5 there). Newton then finishes.
    """
    K, nx = pr.K, pr.nx
    D = np.diag(pr.noise)
    F = F.copy()
    F[pr.clamped] = 0.0

    def forward(F):
        P = np.empty((K + 1, nx, nx))
        P[0] = pr.P0
        J = 0.0
        for k in range(K):
            Fk = F[k]
            PF = P[k] @ Fk.T
            Sy = np.block([[P[k], PF], [PF.T, Fk @ (P[k] + D) @ Fk.T + pr.action_cov[k]]])
            J += 0.5 * np.sum(pr.cost_C[k] * Sy)
            G = np.hstack([pr.A[k], pr.B[k]])
            P[k + 1] = symmetrise(G @ Sy @ G.T + pr.process_cov[k])
        return P, J + 0.5 * np.sum(pr.final_C * P[K])

    def block(k, S, Pk):
        H, _ = _q_function(pr, k, S, np.zeros(nx))
        r = ~pr.clamped[k]
        Fk = np.zeros((pr.nu, nx))
        if r.any():
            Fk[r] = -np.linalg.solve(H[nx:, nx:][np.ix_(r, r)], H[nx:, :nx][r]) @ _shrink(Pk, D)
        S_new, _ = _value(H, np.zeros(nx + pr.nu), Fk, np.zeros(pr.nu), nx)
        return Fk, S_new

    P, J = forward(F)
    history = [J]
    pairs = 0
    for pairs in range(1, max_pairs + 1):
        S = pr.final_C
        Ss = [None] * (K + 1)
        Ss[K] = S
        for k in range(K - 1, -1, -1):  # the past, hence P_k, fixed
            F[k], S = block(k, S, P[k])
            Ss[k] = S
        Pk = pr.P0.copy()
        for k in range(K):  # the future, hence S_{k+1}, fixed
            F[k], _ = block(k, Ss[k + 1], Pk)
            Fk = F[k]
            Acl = pr.A[k] + pr.B[k] @ Fk
            Pk = symmetrise(Acl @ Pk @ Acl.T + pr.B[k] @ (Fk @ D @ Fk.T + pr.action_cov[k]) @ pr.B[k].T
                            + pr.process_cov[k])
        P, J = forward(F)
        history.append(J)
        if history[-2] - J <= rel_tol * max(abs(J), 1e-300):
            break
    return F, history, pairs


def _newton(pr: LQProblem, F0: np.ndarray, tol: float, max_iter: int):
    a = _mean_part(pr)
    F, sweep_history, pairs = _cov_sweeps(pr, F0, 1e-3, 100)
    F, _, info = _cov_part(pr, F, tol, max_iter)
    _, m = _mean_gradient(pr, a)
    e = a - np.einsum("kij,kj->ki", F, m[:-1])
    info = {**info, "sweep_pairs": pairs, "sweep_history": sweep_history}
    return F, e, moments(pr, F, e).total, info


def _lqr_gains(pr: LQProblem) -> np.ndarray:
    """The noise-blind gains (Riccati, box rows 0): the covariance part's optimum at ϖ = 0."""
    K, nx = pr.K, pr.nx
    F = np.zeros((K, pr.nu, nx))
    S, s = pr.final_C, pr.final_c
    for k in range(K - 1, -1, -1):
        H, h = _q_function(pr, k, S, s)
        r = ~pr.clamped[k]
        if r.any():
            F[k, r] = -np.linalg.solve(H[nx:, nx:][np.ix_(r, r)], H[nx:, :nx][r])
        S, s = _value(H, h, F[k], np.zeros(pr.nu), nx)
    return F


# -- IPOPT on the exact Hessian ------------------------------------------------------------------
def _step_sx(nx: int, nu: int):
    """One step of the moments for IPOPT: ``(m, P, J, vec F, e, par) -> (m', P', J + E ℓ_k [+ E ℓ_K])``.

    The final term enters through the last step's parameters (``Cn, cn``, zero before), so the
    chain is one mapped step and :class:`MomentHessian` applies as it is.
    """
    n = nx + nu
    m, P, J = ca.SX.sym("m", nx), ca.SX.sym("P", nx, nx), ca.SX.sym("J")
    F, e = ca.SX.sym("F", nu, nx), ca.SX.sym("e", nu)
    syms = dict(A=(nx, nx), B=(nx, nu), c=(nx, 1), W=(nx, nx), C=(n, n), q=(n, 1), kappa=(1, 1), Sig=(nu, nu),
                noise=(nx, 1), Cn=(nx, nx), qn=(nx, 1), kn=(1, 1))
    v = {name: ca.SX.sym(name, *shape) for name, shape in syms.items()}
    D = ca.diag(v["noise"])
    mu = ca.vertcat(m, F @ m + e)
    PF = P @ F.T
    Sy = ca.blockcat([[P, PF], [PF.T, F @ (P + D) @ F.T + v["Sig"]]])
    EY = 0.5 * ca.bilin(v["C"], mu, mu) + 0.5 * ca.trace(v["C"] @ Sy) + ca.dot(v["q"], mu) + v["kappa"]
    G = ca.horzcat(v["A"], v["B"])
    m_next = G @ mu + v["c"]
    P_next = G @ Sy @ G.T + v["W"]
    P_next = 0.5 * (P_next + P_next.T)
    EYn = 0.5 * ca.bilin(v["Cn"], m_next, m_next) + 0.5 * ca.trace(v["Cn"] @ P_next) + ca.dot(v["qn"], m_next) + v["kn"]
    par = ca.vertcat(*(ca.vec(v[name]) for name in syms))
    f = ca.Function("lq_moment_step", [m, P, J, ca.vec(F), e, par], [m_next, P_next, J + EY + EYn], {"cse": True})
    return f, par.numel()


class _LQNLP:
    """IPOPT over ``col_k(vec F_k, e_k)`` for one shape ``(K, nx, nu)``; built once and reused."""

    def __init__(self, K: int, nx: int, nu: int):
        t0 = time.perf_counter()
        self.K, self.nx, self.nu = K, nx, nu
        step, n_par = _step_sx(nx, nu)
        self.n_par = n_par
        # IPOPT's default bound_relax_factor relaxes the box rows' bounds by 1e-8
        self._nlp = moment_nlp("noise_aware_lq", step, n_par, K, nx, nu,
                               {"tol": 1e-12, "max_iter": 1000, "bound_relax_factor": 0.0})
        self.solver, self.cost = self._nlp.solver, self._nlp.cost
        self.build_seconds = time.perf_counter() - t0

    def parameters(self, pr: LQProblem) -> np.ndarray:
        K, nx = pr.K, pr.nx
        cols = []
        for k in range(K):
            last = k == K - 1
            Cn = pr.final_C if last else np.zeros((nx, nx))
            qn = pr.final_c if last else np.zeros(nx)
            kn = pr.final_const if last else 0.0
            parts = (pr.A[k], pr.B[k], pr.c[k], pr.process_cov[k], pr.cost_C[k], pr.cost_c[k], pr.cost_const[k],
                     pr.action_cov[k], pr.noise, Cn, qn, kn)
            cols.append(np.concatenate([np.reshape(v, -1, order="F") for v in parts]))
        par = np.stack(cols, axis=1)
        return np.concatenate([par.reshape(-1, order="F"), pr.m0, pr.P0.reshape(-1, order="F")])

    def pack(self, F, e) -> np.ndarray:
        return np.concatenate([np.concatenate([F[k].reshape(-1, order="F"), e[k]]) for k in range(self.K)])

    def unpack(self, x):
        nF = self.nu * self.nx
        X = np.asarray(x, float).reshape(self.K, nF + self.nu)
        return X[:, :nF].reshape(self.K, self.nx, self.nu).transpose(0, 2, 1).copy(), X[:, nF:].copy()

    def bounds(self, pr: LQProblem):
        nF = self.nu * self.nx
        lb = np.full((self.K, nF + self.nu), -np.inf)
        ub = np.full_like(lb, np.inf)
        for k in range(self.K):
            rows = np.tile(pr.clamped[k], self.nx)  # vec F is column-major: row i of every column
            lb[k, :nF][rows] = ub[k, :nF][rows] = 0.0
            lb[k, nF:] = np.where(pr.clamped[k], pr.lower[k], -np.inf)
            ub[k, nF:] = np.where(pr.clamped[k], pr.upper[k], np.inf)
        return lb.reshape(-1), ub.reshape(-1)


@lru_cache(maxsize=8)
def _lq_nlp(K: int, nx: int, nu: int) -> _LQNLP:
    return _LQNLP(K, nx, nu)


def _ipopt(pr: LQProblem, F, e):
    nlp = _lq_nlp(pr.K, pr.nx, pr.nu)
    lb, ub = nlp.bounds(pr)
    x0 = np.clip(nlp.pack(F, e), lb, ub)
    sol = nlp.solver(x0=x0, p=nlp.parameters(pr), lbx=lb, ubx=ub)
    st = nlp.solver.stats()
    if not st["success"]:
        raise RuntimeError(f"noise-aware LQ (IPOPT) did not converge at K={pr.K}: IPOPT says {st['return_status']}")
    F, e = nlp.unpack(np.asarray(sol["x"]).ravel())
    info = {"status": st["return_status"], "iterations": int(st["iter_count"]), "build_seconds": nlp.build_seconds}
    return F, e, float(sol["f"]), info


# -- the public solver ---------------------------------------------------------------------------
def noise_aware_lq(problem: LQProblem, start: LinearGaussianController | None = None, method: str = "newton",
                   tol: float = 1e-12, max_iter: int = 200) -> LQSolution:
    """Return the static feedback on ``x̃`` of least expected cost on ``problem`` (SPEC §10, §12).

    ``method="newton"`` (default): the mean actions from the means' LQ problem (exact; a primal
    active set for the box rows), the gains by Newton's method on ``J_cov`` in DDP form from
    ``start``'s gains (default: the noise-blind LQR gains), until the predicted decrease is
    below ``tol`` relative. ``"sweeps"``: exact block coordinate descent (``J`` never rises,
    but it converges linearly and slowly: a check, and ``max_iter`` counts sweep pairs).
    ``"ipopt"``: IPOPT on the exact Hessian of the whole ``J(F, e)`` from ``start`` (default
    the noise-blind LQR). ``J`` is non-convex in ``F`` where ``ϖ > 0``: each finds a local
    optimum; from the LQR start the three agree in the tests. The controller's ``Σ_k`` is
    ``problem.action_cov``.
    """
    if not isinstance(problem, LQProblem):
        raise UsageError(f"problem must be an LQProblem, got {type(problem).__name__}")
    if method not in METHODS:
        raise UsageError(f"method: unknown value {method!r} (choose from {', '.join(METHODS)})")
    check_nonnegative("tol", tol)
    if int(max_iter) != max_iter or max_iter < 1:
        raise UsageError(f"max_iter: must be a positive integer, got {max_iter!r}")
    pr = problem
    pr.check_convex()
    t0 = time.perf_counter()
    if start is None:
        F0 = _lqr_gains(pr)
        e0 = None
    else:
        if not isinstance(start, LinearGaussianController) or (start.K, start.nu, start.nx) != (pr.K, pr.nu, pr.nx):
            raise UsageError(f"start must be a LinearGaussianController with K={pr.K}, nu={pr.nu}, nx={pr.nx}")
        F0, e0 = np.array(start.F), np.array(start.e)
        F0[pr.clamped] = 0.0  # the box rows carry no feedback
    if method == "newton" and not np.any(pr.noise):
        # at ϖ = 0 the LQR is the optimum (see lqr_controller): nothing to iterate
        ctl = lqr_controller(pr)
        F, e = np.asarray(ctl.F), np.asarray(ctl.e)
        J, info = moments(pr, F, e).total, {"iterations": 0, "converged": True}
    elif method == "newton":
        F, e, J, info = _newton(pr, F0, tol, int(max_iter))
    else:
        if e0 is None:  # the noise-blind LQR: its gains, and the means' optimum
            _, m = _mean_gradient(pr, a := _mean_part(pr))
            e0 = a - np.einsum("kij,kj->ki", F0, m[:-1])
        if method == "sweeps":
            F, e, J, info = _sweeps(pr, F0, e0, tol, 2 * int(max_iter))
        else:
            F, e, J, info = _ipopt(pr, F0, e0)
    info = {"method": method, "seconds": time.perf_counter() - t0, **info}
    ctl = LinearGaussianController.from_covariance(F, e, pr.action_cov, computed_by="noise-aware LQ")
    return LQSolution(ctl, J, info)


def lqr_controller(problem: LQProblem) -> LinearGaussianController:
    """The noise-blind optimum (the optimum at ``ϖ = 0``): the Riccati gains (box rows 0) and the means' optimum.

    Exact and direct: at ``ϖ = 0`` every block minimiser is the greedy gain whatever ``P_k``, so the
    finite-horizon LQR is the optimum of ``J_cov``; the mean part does not depend on ϖ at all.
    """
    if not isinstance(problem, LQProblem):
        raise UsageError(f"problem must be an LQProblem, got {type(problem).__name__}")
    problem.check_convex()
    F = _lqr_gains(problem)
    a = _mean_part(problem)
    _, m = _mean_gradient(problem, a)
    return LinearGaussianController.from_covariance(F, a - np.einsum("kij,kj->ki", F, m[:-1]), problem.action_cov,
                                                   computed_by="LQR")


def noise_blind_lq(problem: LQProblem) -> LQSolution:
    """Return :func:`lqr_controller` and its expected cost under the problem's own ϖ (what ignoring it costs)."""
    t0 = time.perf_counter()
    ctl = lqr_controller(problem)
    info = {"method": "riccati", "planned_cost": expected_cost(problem.replace(noise=0.0), ctl),
            "seconds": time.perf_counter() - t0}
    return LQSolution(ctl, expected_cost(problem, ctl), info)
