"""The Newton-accelerated EM step on the controller's mean parameters (SPEC §7b).

Why. When each posterior becomes the next prior, EM's step in ``(F, e)`` shrinks as fast as
``Σ`` does, so the paper's iteration crawls (SPEC §7b), and at a small temperature (needed for
an unbiased objective) the pseudo-observations are weak and EM's fraction of missing
information is close to one. The information matrix is the Jacobian of the EM map, so

    θ^i + (I − 𝓘)⁻¹ (θ_EM − θ^i) = θ^i + (−∇²L)⁻¹ (−∇²𝓛) (θ_EM − θ^i) ≈ θ^i + (−∇²L)⁻¹ ∇L

is Newton's step on the observed-data log-likelihood ``L_θ(Y)`` (Louis 1982; Jamshidian and
Jennrich 1997), the ``≈`` being the Fisher identity ``∇𝓛 = ∇L`` at ``θ^i`` (SPEC §5).

What. With ``Σ`` held (so a gain cannot hide the measurement noise ``F ϖ Fᵀ`` in ``Σ``,
SPEC §7b), a damped Newton iteration on ``(F, e)``. Far from the optimum ``∇²L`` is indefinite
(from the drift start about a third of its 300 eigenvalues are positive), so the step uses its
absolute eigenvalues ("saddle-free" Newton, Dauphin et al. 2014) in Jacobi-scaled coordinates
``D = sqrt|diag ∇²L|``, which makes it invariant to how each parameter is scaled (the last
step's gain, seen only through ``Qu``, moves as freely as the first):

    d = D⁻¹ V (|Λ| + μ·max|Λ|)⁻¹ Vᵀ D⁻¹ ∇L,      D⁻¹(−∇²L)D⁻¹ = V Λ Vᵀ.

Where ``−∇²L`` is positive definite and ``μ → 0`` this is Newton's step, which converges
quadratically.

A candidate is accepted when ``L`` rises; ``μ`` shrinks after a good step and
grows after a poor one (the trust-region rule on actual vs predicted rise). The optimizer takes
the plain EM step instead if Newton ends below it, so ``L`` never falls.

Coordinates (the flat directions). Newton's step itself does not depend on linear coordinates,
but the damped, Jacobi-scaled one does. In ``(F, e)`` a gain also moves the mean action by
``F_k m̂_k``; on the point mass near its target ``|m̂_k| ≈ 20`` against a spread of about 0.5, so pure feedback is
nearly collinear with the offset, the scaled Hessian's condition is ``1e7``, and the damping holds
the late gains back (from the noise-blind LQR the late y-gain went −19.7 → −13.5 → −2.2 → −1.6 →
−0.61 over four exact-model iterations). In the mean-centred coordinates of
:func:`mean_centred_coordinates` the condition is ``3e2`` and one iteration reaches the optimum's
gains; from the weak drift start, though, far from the optimum, they are slower than ``(F, e)``
(+4 % against +0.02 % after 15 iterations). ``coordinates`` may hold both: each keeps its own
damping and each try keeps the larger rise. Measured in ``docs/em_optimum.md``.

Measured on the exact point mass (``docs/em_optimum.md``): in EM's own metric ``−∇²𝓛`` the same
iteration converges in one EM iteration from the noise-blind LQR, but from the drift start the
complete-data information is so much stiffer than ``∇²L`` (the planning noise is at the floor)
that the damping never let it move (+964 % after 15 iterations); the Jacobi scaling does not
have that problem.
"""

from __future__ import annotations

from typing import Callable, NamedTuple, Sequence

import numpy as np

from ..controllers import theta_step_layout
from ..numerics import symmetrise

MU_MIN, MU_MAX = 1e-10, 1e8


class NewtonResult(NamedTuple):
    """Where the Levenberg–Marquardt iteration ended and what it did."""

    theta: np.ndarray
    loglik: float
    mu: tuple
    """The damping of each coordinate system to start the next iteration with."""
    steps: list
    """Per attempted step and coordinate system: ``{"mu", "loglik", "rho", "accepted", "coordinates",
    "grad_norm", "condition", "ascent_directions"}`` (the last three: the Jacobi-scaled gradient's norm,
    ``max|λ| / min|λ|`` of the scaled Hessian and its number of directions of positive curvature of
    ``L``, at the step's start, in that step's coordinates)."""
    hessians: int
    """Exact Hessians evaluated."""
    stopped: str = ""
    """Why the iteration ended: ``"gradient"`` (the scaled gradient at ``grad_tol``), ``"rise"`` (a rise
    below ``tol``), ``"steps"`` (``max_steps`` taken) or ``"no-rise"`` (no damping found a rise)."""
    grad_norm: float = float("nan")
    """The Jacobi-scaled gradient's norm at the last Hessian evaluated."""


def levenberg_marquardt(
    theta0: np.ndarray,
    index: np.ndarray,
    loglik_grad_hess: Callable[[np.ndarray], tuple[float, np.ndarray, np.ndarray]],
    loglik: Callable[[np.ndarray], float],
    mu0,
    max_steps: int,
    tol: float = 1e-10,
    max_tries: int = 12,
    coordinates: Sequence[Callable[[np.ndarray], np.ndarray] | None] = (None,),
    grad_tol: float = 0.0,
) -> NewtonResult:
    """Maximise ``L`` over ``θ[index]`` by damped saddle-free Newton (see the module docstring).

    Parameters
    ----------
    theta0 : [n] the start ``θ^i``
    index : [m] the positions of the optimised parameters (``F`` and ``e``)
    loglik_grad_hess : ``θ -> (L, ∇L [m], ∇²L [m, m])``, the derivatives in the ``index`` parameters
    loglik : ``θ -> L`` (cheap; used to test candidates)
    mu0 : float or one per coordinate system
        Initial damping, relative to the largest curvature.
    max_steps : accepted steps at most (each costs one Hessian)
    tol : relative rise of ``L`` below which the iteration stops
    coordinates : each ``θ -> T [m, m]`` (``None``: the identity)
        Linear changes of coordinates ``δθ[index] = T δφ`` in which a step is taken (its Jacobi
        scaling, damping and eigenvalues are those of ``Tᵀ ∇²L T``), re-evaluated at every
        Hessian. With several, each has its own damping, every try takes the step in each
        (one more cheap ``L`` per system; the Hessian is shared) and the largest rise is kept.
    grad_tol : the iteration also stops once the Jacobi-scaled gradient's norm in the first
        coordinates is at most this, before another step is tried
    """
    def local_model(theta):
        L, g, H = loglik_grad_hess(theta)
        return L, [_DenseStep(_scaled_system(g, H, None if c is None else c(theta))) for c in coordinates]

    return damped_newton(theta0, index, local_model, loglik, mu0, len(coordinates), max_steps, tol, max_tries, grad_tol)


def damped_newton(theta0, index, local_model, loglik, mu0, n_systems: int, max_steps: int, tol: float = 1e-10,
                  max_tries: int = 12, grad_tol: float = 0.0) -> NewtonResult:
    """The Levenberg–Marquardt iteration shared by the dense and the stage-wise step.

    ``local_model(θ) -> (L, systems)``: one local model per coordinate system, each with ``where``
    (its step's diagnostics, ``grad_norm`` among them) and ``step(μ) -> (δθ[index], predicted rise)``,
    or ``None`` where the damped model has no maximum (a failed try). The rest is as
    :func:`levenberg_marquardt` says.
    """
    theta = np.array(theta0, dtype=float)
    mus = np.clip(np.broadcast_to(np.asarray(mu0, float), (n_systems,)), MU_MIN, MU_MAX).copy()
    L, systems = local_model(theta)
    n_hess = 1
    log: list[dict] = []
    stopped, grad_norm = "steps", float("nan")
    for step in range(max_steps):
        if step:
            L, systems = local_model(theta)
            n_hess += 1
        grad_norm = systems[0].where["grad_norm"]
        if grad_norm <= grad_tol:
            stopped = "gradient"
            break
        accepted = False
        for _ in range(max_tries):
            tries = []
            for which, sy in enumerate(systems):
                proposal = sy.step(mus[which])
                if proposal is None:
                    Lc, rho, ok, cand = -np.inf, -np.inf, False, None
                else:
                    d, pred = proposal
                    cand = theta.copy()
                    cand[index] += d
                    Lc = loglik(cand)
                    rho = (Lc - L) / pred if pred > 0 else -np.inf
                    ok = bool(np.isfinite(Lc) and Lc > L)
                tries.append((Lc if ok else -np.inf, which, cand, rho, ok))
                log.append({"mu": float(mus[which]), "loglik": float(Lc), "rho": float(rho) if np.isfinite(rho) else None,
                            "accepted": False, "coordinates": which, **sy.where})
                # the trust-region rule of Moré (1978), on the ratio of actual to predicted rise
                if ok:
                    mus[which] = max(MU_MIN, mus[which] / 10.0) if rho > 0.75 else (
                        min(MU_MAX, 4.0 * mus[which]) if rho < 0.25 else mus[which])
                else:
                    mus[which] = min(MU_MAX, 10.0 * mus[which])
            Lc, which, cand, rho, ok = max(tries, key=lambda t: t[0])
            if ok:
                accepted = True
                log[len(log) - len(systems) + which]["accepted"] = True
                break
        if not accepted:
            stopped = "no-rise"
            break
        rise = Lc - L
        theta = cand
        if rise <= tol * max(1.0, abs(L)) or step == max_steps - 1:
            L = Lc
            stopped = "rise" if rise <= tol * max(1.0, abs(L)) else "steps"
            break
    return NewtonResult(theta=theta, loglik=float(L), mu=tuple(float(m) for m in mus), steps=log, hessians=n_hess,
                        stopped=stopped, grad_norm=grad_norm)


class _DenseStep:
    """The saddle-free step of one scaled system: ``δθ = T D⁻¹ V (|Λ| + μ·max|Λ|)⁻¹ Vᵀ D⁻¹ g``."""

    def __init__(self, sy: "_ScaledSystem"):
        self.sy, self.where = sy, sy.where

    def step(self, mu: float):
        sy = self.sy
        d = (sy.V @ (sy.gs / (sy.absl + mu * sy.top))) / sy.D
        pred = float(sy.g @ d - 0.5 * d @ sy.H @ d)
        return (d if sy.T is None else sy.T @ d), pred


class _ScaledSystem(NamedTuple):
    """One step's quadratic model in coordinates ``φ`` (``δθ = T δφ``), Jacobi-scaled and diagonalised."""

    T: np.ndarray | None
    g: np.ndarray
    H: np.ndarray
    """``−Tᵀ ∇²L T``, symmetrised."""
    D: np.ndarray
    V: np.ndarray
    absl: np.ndarray
    top: float
    gs: np.ndarray
    where: dict
    """The scaled gradient's norm and the condition of the scaled Hessian (the flat directions, SPEC §7b)."""


def _scaled_system(g, H, T) -> _ScaledSystem:
    gi, Hi = np.asarray(g, float), -np.asarray(H, float)
    if T is not None:
        T = np.asarray(T, float)
        gi, Hi = T.T @ gi, T.T @ Hi @ T
    Hi = symmetrise(Hi)
    dg = np.abs(np.diag(Hi))
    D = np.sqrt(np.maximum(dg, 1e-12 * max(dg.max(), 1e-300)))
    lam, V = np.linalg.eigh(Hi / D[:, None] / D[None, :])
    absl, top = np.abs(lam), max(np.abs(lam).max(), 1e-300)
    # how hard this step is: the scaled gradient's norm, and the condition number of
    # |D⁻¹ ∇²L D⁻¹| that the damping μ·max|λ| caps
    where = {"grad_norm": float(np.linalg.norm(gi / D)), "condition": float(top / max(absl.min(), 1e-300)),
             "ascent_directions": int(np.sum(lam < 0))}
    return _ScaledSystem(T=T, g=gi, H=Hi, D=D, V=V, absl=absl, top=top, gs=V.T @ (gi / D), where=where)


def mean_centred_coordinates(Ad, Bd, cd, x1_mean, nx: int, nu: int) -> Callable[[np.ndarray], np.ndarray]:
    """Return ``θ -> T``: the change to ``u_k = F_k (x̃_k − m̂_k) + ē_k`` for :func:`levenberg_marquardt`.

    Why (SPEC §7b, the flat directions). In ``(F, e)`` a feedback gain also moves the mean action
    by ``F_k m̂_k``; where the state's mean ``m̂_k`` is large against its spread (the point mass
    near its target, ``|m̂| ≈ 20`` at a spread of about 0.5), a gain and the offset are nearly
    collinear, and the damped step moves the gain a fraction of the way. With ``ē_k = e_k + F_k m̂_k``
    a gain changes only the feedback on the deviation from the mean. ``m̂_k`` is the predicted mean
    of the state the controller acts on under the model's mean dynamics and the current controller
    (the measurement noise has mean zero), held fixed within a step, so the map is linear:
    ``δe_k = δē_k − δF_k m̂_k``. The stored controller keeps its ``(F, e)``.

    ``Ad [K, nx, nx]``, ``Bd [K, nx, nu]``, ``cd [K, nx]``: the model's mean dynamics; ``x1_mean``: ``m̂_1``.
    ``T`` acts on the optimised parameters of every step, ``(vec F_k, e_k)`` in ``θ``'s order
    (:func:`~emgps_casadi.controllers.theta_step_layout`, ``vec`` column-major).
    """
    K, m = np.shape(Ad)[0], nx * nu + nu
    blocks = mean_centred_blocks(Ad, Bd, cd, x1_mean, nx, nu)

    def T_of(theta):
        Tk = blocks(theta)
        T = np.zeros((K * m, K * m))
        for k in range(K):
            T[k * m:(k + 1) * m, k * m:(k + 1) * m] = Tk[k]
        return T

    return T_of


def mean_centred_blocks(Ad, Bd, cd, x1_mean, nx: int, nu: int) -> Callable[[np.ndarray], np.ndarray]:
    """Return ``θ -> T [K, m, m]``: the diagonal blocks of :func:`mean_centred_coordinates`'s ``T``
    (the change acts within each step, so ``T`` is block-diagonal; the stage-wise step takes it so)."""
    Ad, Bd, cd = (np.asarray(a, float) for a in (Ad, Bd, cd))
    K = Ad.shape[0]
    lay = theta_step_layout(nx, nu)
    n_f, m = nx * nu, nx * nu + nu
    rows = np.repeat(np.arange(nu), nx)      # e_i's row, for every (i, j)
    cols = np.tile(np.arange(nx), nu) * nu + rows  # vec F's column-major position of F[i, j]
    js = np.tile(np.arange(nx), nu)

    def blocks(theta):
        steps = np.asarray(theta, float).reshape(K, lay.size)
        F = steps[:, lay.F].reshape(K, nx, nu).transpose(0, 2, 1)
        e = steps[:, lay.e]
        T = np.broadcast_to(np.eye(m), (K, m, m)).copy()
        mean = np.asarray(x1_mean, float)
        for k in range(K):
            T[k, n_f + rows, cols] = -mean[js]
            mean = Ad[k] @ mean + Bd[k] @ (F[k] @ mean + e[k]) + cd[k]
        return T

    return blocks
