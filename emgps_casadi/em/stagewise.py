"""The Newton step on ``L_θ(Y)`` in time linear in the horizon, by a Riccati recursion (SPEC §7b).

Why. The dense step of :mod:`.steps` forms the ``(K·q)²`` Hessian and its eigensystem: at K = 30
that is most of an EM iteration (13 ms for the Hessian, 9 ms for each eigensystem), and it grows
as K³. The filter that defines ``L`` is a recursion over the steps, so Newton's step has the
stage-wise structure that lets DDP take it in O(K): it solves the quadratic program

    max Σ_k ℓ_kᵀ z_k + ½ z_kᵀ W_k z_k − ½ μ δθ_kᵀ D_k² δθ_k,   δs_{k+1} = A_k δs_k + B_k δθ_k,  δs_1 = 0,

with ``z_k = (δs_k, δθ_k)`` and ``W_k`` the stage Lagrangians' Hessians at the adjoints
(:meth:`~emgps_casadi.inference.filter_hessian.FilterHessian.stage_model`), whose reduced
Hessian is exactly ``∇²L − μ D²`` (Dunn and Bertsekas 1989; Pantoja 1988). So the step is

    d = (−∇²L + μ D²)⁻¹ ∇L,

Levenberg–Marquardt's, with ``D² = |diag ∇²L|`` (Jacobi scaling, as the dense step; its diagonal
blocks come from the same recursion, ``H_kk = W_θθ,k + B_kᵀ M_{k+1} B_k``,
``M_k = W_ss,k + A_kᵀ M_{k+1} A_k``). The recursion is that step exactly when ``−∇²L + μ D²`` is
positive definite, which is when every stage's pivot is (the recursion is a block factorisation
of the reduced Hessian); the tests check both against the dense Hessian.

Departure from the dense step. Far from the optimum ``∇²L`` is indefinite. The dense step then
takes the absolute eigenvalues of the whole scaled Hessian ("saddle-free"); this one damps until
the model is concave (a try whose damped model is not counts as failed and ``μ`` grows tenfold,
the usual DDP regularisation). Where ``−∇²L`` is positive definite and ``μ → 0`` both are Newton's
step; from the weak drift start on the exact point mass the damped one is slower (+1.4 % above the
optimum after 15 iterations against +0.02 %). Taking the absolute eigenvalues of each stage's
indefinite pivot instead (a stage-wise saddle-free step) was slower still there (+6.7 %).
``μ`` is relative to the unit scaled diagonal (the dense step's is relative to the largest scaled
eigenvalue, which would need the eigensystem; scaling it by the largest eigenvalue of the diagonal
blocks instead made the drift start slower still).

Also tried and dropped: a hybrid that takes this step where one undamped Riccati pass finds the
model concave and the dense saddle-free step elsewhere. It matched the dense step's results on the
true point mass (6 of 6 seed-conditions within 1 % of the optimum from both starts, 3 seeds), but
the fitted models' ``∇²L`` is indefinite at the smallest damping at most iterates, even from the
LQR start (54 of 270 accepted steps were stage-wise from there, 41 of 450 from the drift start),
so it paid for both models and saved nothing at K = 30.
"""

from __future__ import annotations

from typing import Callable, Sequence

import numpy as np
from scipy.linalg.lapack import dpotrf, dpotrs

from ..inference.filter_hessian import StageModel
from .steps import NewtonResult, damped_newton


def in_coordinates(sm: StageModel, T: np.ndarray | None) -> StageModel:
    """Return the model in coordinates ``δθ_k = T_k δφ_k`` (``T [K, q, q]``, one block per step)."""
    if T is None:
        return sm
    Tt = np.transpose(T, (0, 2, 1))
    return sm._replace(grad=np.einsum("kji,kj->ki", T, sm.grad), B=sm.B @ T, Wst=sm.Wst @ T,
                       Wtt=Tt @ sm.Wtt @ T, lt=np.einsum("kji,kj->ki", T, sm.lt))


def diagonal_blocks(sm: StageModel) -> np.ndarray:
    """Return ``∂²L/∂θ_k²`` for every step, ``[K, q, q]``, by the backward recursion on ``M_k``."""
    K = sm.A.shape[0]
    M = np.zeros_like(sm.Wss[0])
    out = np.empty_like(sm.Wtt)
    for k in reversed(range(K)):
        out[k] = sm.Wtt[k] + sm.B[k].T @ M @ sm.B[k]
        M = sm.Wss[k] + sm.A[k].T @ M @ sm.A[k]
    return out


def riccati_step(sm: StageModel, damping: np.ndarray):
    """Return ``(d [K, q], predicted rise)`` maximising the quadratic model minus ``½ Σ δθᵀ diag(damping) δθ``.

    ``None`` when ``−∇²L + diag(damping)`` is not positive definite (a stage's pivot is not). The
    predicted rise is the model's, without the damping: ``∇Lᵀd + ½ dᵀ∇²L d``.
    """
    K, ns, q = sm.B.shape
    S = np.zeros((ns, ns))
    sv = np.zeros(ns)
    kff = np.empty((K, q))
    Kfb = np.empty((K, q, ns))
    value = 0.0  # the damped program's optimum, accumulated as the value function's constant
    for k in reversed(range(K)):
        A, B = sm.A[k], sm.B[k]
        SB = S @ B
        Qtt = B.T @ SB - sm.Wtt[k]
        Qtt[np.diag_indices(q)] += damping[k]
        Qts = SB.T @ A - sm.Wst[k].T
        qt = B.T @ sv - sm.lt[k]
        Lc, info = dpotrf(Qtt, lower=1, clean=0)
        if info:
            return None
        sol, _ = dpotrs(Lc, np.column_stack([qt, Qts]), lower=1)
        kff[k], Kfb[k] = -sol[:, 0], -sol[:, 1:]
        value += 0.5 * qt @ kff[k]
        if k:
            AS = A.T @ S
            S = AS @ A - sm.Wss[k] + Qts.T @ Kfb[k]
            S = 0.5 * (S + S.T)
            sv = A.T @ sv - sm.ls[k] + Qts.T @ kff[k]
    d = np.empty((K, q))
    ds = np.zeros(ns)
    for k in range(K):
        d[k] = kff[k] + Kfb[k] @ ds
        ds = sm.A[k] @ ds + sm.B[k] @ d[k]
    # the rise the undamped model predicts: the damped optimum's, plus the damping it paid
    return d, float(-value + 0.5 * np.sum(damping * d * d))


def stagewise_levenberg_marquardt(
    theta0: np.ndarray,
    index: np.ndarray,
    stage_model: Callable[[np.ndarray], StageModel],
    loglik: Callable[[np.ndarray], float],
    mu0,
    max_steps: int,
    tol: float = 1e-10,
    max_tries: int = 12,
    coordinates: Sequence[Callable[[np.ndarray], np.ndarray] | None] = (None,),
    grad_tol: float = 0.0,
) -> NewtonResult:
    """Maximise ``L`` over ``θ[index]`` by damped Newton steps from :func:`riccati_step`.

    The arguments are those of :func:`~emgps_casadi.em.steps.levenberg_marquardt` but for
    ``stage_model`` (``θ -> StageModel`` of the ``index`` parameters, ``q`` per step, in ``θ``'s
    order; its ``L`` is the one ``loglik`` gives) and ``coordinates`` (each ``θ -> T [K, q, q]``,
    one block per step). The acceptance rule, the trust-region update of ``μ`` and the stopping
    rules are the same (:func:`~emgps_casadi.em.steps.damped_newton`); a try whose damped model is
    not concave counts as a failed one, so ``μ`` grows tenfold.
    """
    def local_model(theta):
        sm = stage_model(theta)
        Ts = [None if c is None else np.asarray(c(theta), float) for c in coordinates]
        return sm.L, [_StagewiseStep(in_coordinates(sm, T), T) for T in Ts]

    return damped_newton(theta0, index, local_model, loglik, mu0, len(coordinates), max_steps, tol, max_tries, grad_tol)


class _StagewiseStep:
    """One coordinate system's Jacobi-scaled stage-wise model."""

    def __init__(self, sm: StageModel, T: np.ndarray | None = None):
        self.sm, self.T = sm, T
        dg = np.abs(np.diagonal(diagonal_blocks(sm), axis1=1, axis2=2))
        self.D2 = np.maximum(dg, 1e-12 * max(dg.max(), 1e-300))
        self.where = {"grad_norm": float(np.linalg.norm(sm.grad / np.sqrt(self.D2))), "condition": None,
                      "ascent_directions": None}

    def step(self, mu: float):
        res = riccati_step(self.sm, mu * self.D2)
        if res is None:
            return None
        d, pred = res
        return (d if self.T is None else np.einsum("kij,kj->ki", self.T, d)).reshape(-1), pred
