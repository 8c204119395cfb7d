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
quadratically. A candidate is accepted when ``L`` rises; ``μ`` shrinks after a good step and
grows after a poor one (the trust-region rule on actual vs predicted rise). The optimizer takes
the plain EM step instead if Newton ends below it, so ``L`` never falls.

Measured on the exact point mass (``docs/em_optimum.md``): in EM's own metric ``−∇²𝓛`` the same
iteration converges in one EM iteration from the noise-blind LQR, but from the drift start the
complete-data information is so much stiffer than ``∇²L`` (the planning noise is at the floor)
that the damping never let it move (+964 % after 15 iterations); the Jacobi scaling does not
have that problem.
"""

from __future__ import annotations

from typing import Callable, NamedTuple

import numpy as np

from ..numerics import symmetrise

MU_MIN, MU_MAX = 1e-10, 1e8


class NewtonResult(NamedTuple):
    """Where the Levenberg–Marquardt iteration ended and what it did."""

    theta: np.ndarray
    loglik: float
    mu: float
    """The damping to start the next iteration with."""
    steps: list
    """Per attempted step: ``{"mu", "loglik", "rho", "accepted", "grad_norm", "condition"}`` (the last two:
    the Jacobi-scaled gradient's norm and ``max|λ| / min|λ|`` of the scaled Hessian at the step's start)."""
    hessians: int
    """Exact Hessians evaluated."""


def levenberg_marquardt(
    theta0: np.ndarray,
    index: np.ndarray,
    loglik_grad_hess: Callable[[np.ndarray], tuple[float, np.ndarray, np.ndarray]],
    loglik: Callable[[np.ndarray], float],
    mu0: float,
    max_steps: int,
    tol: float = 1e-10,
    max_tries: int = 12,
) -> NewtonResult:
    """Maximise ``L`` over ``θ[index]`` by damped saddle-free Newton (see the module docstring).

    Parameters
    ----------
    theta0 : [n] the start ``θ^i``
    index : [m] the positions of the optimised parameters (``F`` and ``e``)
    loglik_grad_hess : ``θ -> (L, ∇L [m], ∇²L [m, m])``, the derivatives in the ``index`` parameters
    loglik : ``θ -> L`` (cheap; used to test candidates)
    mu0 : initial damping, relative to the largest curvature
    max_steps : accepted steps at most (each costs one Hessian)
    tol : relative rise of ``L`` below which the iteration stops
    """
    theta = np.array(theta0, dtype=float)
    mu = float(np.clip(mu0, MU_MIN, MU_MAX))
    L, g, H = loglik_grad_hess(theta)
    n_hess = 1
    log: list[dict] = []
    for step in range(max_steps):
        gi, Hi = np.asarray(g, float), -np.asarray(H, float)
        Hi = symmetrise(Hi)
        dg = np.abs(np.diag(Hi))
        D = np.sqrt(np.maximum(dg, 1e-12 * max(dg.max(), 1e-300)))
        lam, V = np.linalg.eigh(Hi / D[:, None] / D[None, :])
        absl, top = np.abs(lam), max(np.abs(lam).max(), 1e-300)
        gs = V.T @ (gi / D)
        # how hard this step is (issue of the flat directions, SPEC §7b): the scaled gradient's norm
        # and the condition number of |D⁻¹ ∇²L D⁻¹|, which the damping μ·max|λ| caps
        where = {"grad_norm": float(np.linalg.norm(gi / D)), "condition": float(top / max(absl.min(), 1e-300))}
        accepted = False
        for _ in range(max_tries):
            d = (V @ (gs / (absl + mu * top))) / D
            pred = float(gi @ d - 0.5 * d @ Hi @ d)
            cand = theta.copy()
            cand[index] += d
            Lc = loglik(cand)
            rho = (Lc - L) / pred if pred > 0 else -np.inf
            ok = bool(np.isfinite(Lc) and Lc > L)
            log.append({"mu": mu, "loglik": float(Lc), "rho": float(rho) if np.isfinite(rho) else None, "accepted": ok,
                        **where})
            if ok:
                accepted = True
                # the trust-region rule of Moré (1978), on the ratio of actual to predicted rise
                mu = max(MU_MIN, mu / 10.0) if rho > 0.75 else (min(MU_MAX, 4.0 * mu) if rho < 0.25 else mu)
                break
            mu = min(MU_MAX, 10.0 * mu)
        if not accepted:
            break
        rise = Lc - L
        theta = cand
        if rise <= tol * max(1.0, abs(L)) or step == max_steps - 1:
            L = Lc
            break
        L, g, H = loglik_grad_hess(theta)
        n_hess += 1
    return NewtonResult(theta=theta, loglik=float(L), mu=mu, steps=log, hessians=n_hess)
