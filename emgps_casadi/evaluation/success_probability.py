"""The paper's success probability of a linear-Gaussian controller on an exact linear model, without sampling.

The success test (SPEC §10, :mod:`emgps_casadi.evaluation.success_test`) asks for the true position ``x_K`` in one
ellipse and the action ``u_{K−1}`` in another. On a linear model ``x' = A x + B u + c`` under a
controller ``u_k = F_k x̃_k + e_k + w_k`` acting on measurements ``x̃ = x + v`` (``v ~ N(0, ϖ)``,
``w_k ~ N(0, Σ_k)``), the pair ``(p_K, u_{K−1})`` is jointly Gaussian (:func:`success_test_moments`), so
the probability is an integral of a 4-d Gaussian over a product of two ellipses
(:func:`ellipse_pair_probability`): a variance-free number beside the Monte-Carlo count
(:meth:`emgps_casadi.tasks.System.success_probability` for a task's controller).

How the integral is taken. Conditioned on the position, the action is Gaussian with a covariance
that does not depend on it, so

    P = ∫_{E_x} N(p; μ_p, Σ_pp) · P(u ∈ E_u | p) dp.

In whitened coordinates ``ξ`` of a 2-d Gaussian an ellipse is again an ellipse, and along a ray
``ξ = ρ d`` from the origin it is one interval ``[ρ₁, ρ₂]`` (it is convex), whose standard normal
mass is ``(e^{−ρ₁²/2} − e^{−ρ₂²/2}) / 2π`` per unit angle. The inner probability is therefore a 1-d
integral over the ray angle (trapezoidal, periodic) and the outer one the same over angle with a
Gauss–Legendre rule in ``ρ`` on each ray's interval.
"""

from __future__ import annotations

import numpy as np
from scipy.linalg import cho_solve

from ..controllers import LinearGaussianController
from ..errors import NumericalError, UsageError, finite_array

ANGLES = 256
"""Ray angles of each 2-d integral (the integrands have square-root kinks at tangent rays: the
error falls as ``ANGLES^-1.5``; measured against closed forms below 1e-5)."""
RADIAL_NODES = 16
"""Gauss–Legendre nodes along each ray of the outer integral."""
DEGENERATE_FLOOR = 1e-10
"""Smallest conditional action variance, relative to the action's scale (see :func:`ellipse_pair_probability`)."""
ROUNDING = 1e-9
"""A negative eigenvalue within this fraction of the largest is rounding (a singular covariance)."""
RHO_MAX = 8.5
"""Where the outer integral's rays are cut (whitened radius)."""


def success_test_moments(A, B, c, controller: LinearGaussianController, m1, P1, measurement_var) -> tuple[np.ndarray, np.ndarray]:
    """Return the mean [4] and covariance [4, 4] of ``(p_K, u_{K−1})`` (1-based; ``states[K−1, :2]`` and
    ``actions[K−2, :2]`` 0-based) of ``controller`` acting on measurements, from ``x_1 ~ N(m1, P1)``.

    ``A, B, c`` are the model's (time-invariant, or per step ``[K, ...]``); ``measurement_var`` is ϖ,
    a scalar or one variance per state.
    """
    K, nu, nx = controller.F.shape
    if K < 2:
        raise UsageError(f"the success test needs a horizon K >= 2, got K = {K}")
    A, B, c = (np.broadcast_to(np.asarray(a, float), (K,) + np.shape(a)[-d:])
               for a, d in ((A, 2), (B, 2), (c, 1)))
    if A.shape[1:] != (nx, nx) or B.shape[1:] != (nx, nu) or c.shape[1:] != (nx,):
        raise UsageError(f"A, B, c must be [{nx}, {nx}], [{nx}, {nu}], [{nx}] for this controller, got "
                         f"{A.shape[1:]}, {B.shape[1:]}, {c.shape[1:]}")
    R = np.diag(np.broadcast_to(np.asarray(measurement_var, float), (nx,)))

    def step(k, m, S):
        # the action's moments at step k, and the next state's, with their cross-covariance
        F = controller.F[k]
        mu_u, S_xu = F @ m + controller.e[k], S @ F.T
        S_uu = F @ (S + R) @ F.T + controller.cov[k]
        m_next = A[k] @ m + B[k] @ mu_u + c[k]
        S_next = A[k] @ S @ A[k].T + A[k] @ S_xu @ B[k].T + B[k] @ S_xu.T @ A[k].T + B[k] @ S_uu @ B[k].T
        return mu_u, S_uu, m_next, S_next, A[k] @ S_xu + B[k] @ S_uu

    m, S = np.asarray(m1, float), np.asarray(P1, float)
    for k in range(K - 2):
        m, S = step(k, m, S)[2:4]
    # (x_{K-1}, u_{K-2}) 0-based: x_{K-1} = A x_{K-2} + B u_{K-2} + c
    mu_u, S_uu, mean_x, C_xx, C_xu = step(K - 2, m, S)
    mean = np.concatenate([mean_x[:2], mu_u[:2]])
    cov = np.block([[C_xx[:2, :2], C_xu[:2, :2]], [C_xu[:2, :2].T, S_uu[:2, :2]]])
    return mean, 0.5 * (cov + cov.T)


def _ray_intervals(center: np.ndarray, L: np.ndarray, directions: np.ndarray):
    """Return ``(ρ₁, ρ₂)`` [..., n_dir]: where the ray ``ξ = ρ d`` (ρ ≥ 0) is inside ``{ξ : |center + L ξ| ≤ 1}``.

    ``center`` [..., 2] (the ellipse's centre mapped so that the ellipse is the unit disk), ``L`` [2, 2];
    rays that miss have ``ρ₁ = ρ₂ = 0``.
    """
    Ld = directions @ L.T  # [n_dir, 2]
    a = np.sum(Ld**2, axis=-1)
    b = center @ Ld.T  # [..., n_dir]
    cc = np.sum(center**2, axis=-1)[..., None] - 1.0
    disc = b**2 - a * cc
    hit = disc > 0
    root = np.sqrt(np.where(hit, disc, 0.0))
    lo = np.where(hit, np.maximum(0.0, (-b - root) / a), 0.0)
    hi = np.where(hit, np.maximum(0.0, (-b + root) / a), 0.0)
    return lo, hi


def _disk_mass(mean: np.ndarray, cov: np.ndarray, angles: int) -> np.ndarray:
    """Return ``P(|z| ≤ 1)`` for ``z ~ N(mean, cov)``, ``mean`` [..., 2], ``cov`` [2, 2]."""
    L = np.linalg.cholesky(cov)
    phi = 2 * np.pi * np.arange(angles) / angles
    d = np.stack([np.cos(phi), np.sin(phi)], axis=1)
    lo, hi = _ray_intervals(mean, L, d)
    return np.mean(np.exp(-0.5 * lo**2) - np.exp(-0.5 * hi**2), axis=-1)


def _eigenvalues_floored(C: np.ndarray, floor: float, lam=None, V=None) -> np.ndarray:
    """Return the symmetric ``C`` with its eigenvalues raised to ``floor`` (``C`` itself if none is below)."""
    if lam is None:
        lam, V = np.linalg.eigh(C)
    return C if lam.min() >= floor else (V * np.maximum(lam, floor)) @ V.T


def _floored_position_covariance(Cpp: np.ndarray) -> np.ndarray:
    """Return the tested-position covariance with its eigenvalues floored at ``DEGENERATE_FLOOR`` of its scale.

    The position is (nearly) confined to a line when one direction of the state dominates, as in a
    diverging controller's rollouts (entries of 1e60–1e83 whose smaller eigenvalue is rounding, of
    either sign): the floor gives the limit of the outer integral, as for the conditional covariance
    below. It is judged by the eigenvalue ratio, not by whether a Cholesky factorisation fails: one
    can succeed by rounding on a matrix that is singular to working precision. A covariance whose
    negative eigenvalue is beyond rounding is not a covariance: NumericalError.
    """
    Cpp = 0.5 * (Cpp + Cpp.T)
    lam, V = np.linalg.eigh(Cpp)
    if lam.max() <= 0 or lam.min() < -ROUNDING * lam.max():
        raise NumericalError(f"success probability: the tested position's covariance is not positive "
                             f"semi-definite (eigenvalues {lam[0]:.3g}, {lam[1]:.3g})")
    return _eigenvalues_floored(Cpp, DEGENERATE_FLOOR * max(1.0, lam.max()), lam, V)


def ellipse_pair_probability(mean, cov, position_center, position_radii, action_center, action_radii,
                             angles: int = ANGLES, radial_nodes: int = RADIAL_NODES) -> float:
    """Return ``P(p ∈ E_x, u ∈ E_u)`` for ``(p, u) ~ N(mean [4], cov [4, 4])`` and axis-aligned ellipses (see the module docstring)."""
    mean, cov = finite_array("mean", mean, shape=(4,)), finite_array("cov", cov, shape=(4, 4))
    # scaled coordinates: both ellipses become unit disks
    s = np.concatenate([np.asarray(position_radii, float), np.asarray(action_radii, float)])
    o = np.concatenate([np.asarray(position_center, float), np.asarray(action_center, float)])
    m, C = (mean - o) / s, cov / np.outer(s, s)
    Cpp, Cpu, Cuu = C[:2, :2], C[:2, 2:], C[2:, 2:]
    Cpp = _floored_position_covariance(Cpp)
    Lp = np.linalg.cholesky(Cpp)
    gain = cho_solve((Lp, True), Cpu).T  # E[u | p] = m_u + gain (p − m_p)
    cond = Cuu - gain @ Cpu
    cond = 0.5 * (cond + cond.T)
    # A tested action that is (nearly) a function of the position (a controller whose action spread
    # dwarfs its exploration, e.g. one that diverges) has a conditional covariance at rounding level:
    # floor it at DEGENERATE_FLOOR of the action's scale, so the inner probability tends to the
    # indicator of its conditional mean in the ellipse (the limit, integrated less finely).
    cond = _eigenvalues_floored(cond, DEGENERATE_FLOOR * max(1.0, np.abs(Cuu).max()))
    # outer integral over p in whitened coordinates η (p = m_p + Lp η), ray by ray
    phi = 2 * np.pi * np.arange(angles) / angles
    d = np.stack([np.cos(phi), np.sin(phi)], axis=1)
    lo, hi = _ray_intervals(m[:2][None], Lp, d)  # [1, n_dir]
    # beyond ρ = 8.5 the standard normal holds e^{−36} of its mass: the nodes stay where it is
    lo, hi = np.minimum(lo[0], RHO_MAX), np.minimum(hi[0], RHO_MAX)
    x, w = np.polynomial.legendre.leggauss(radial_nodes)
    rho = 0.5 * (hi - lo)[:, None] * (x + 1)[None] + lo[:, None]  # [n_dir, n_r]
    weight = 0.5 * (hi - lo)[:, None] * w[None] * rho * np.exp(-0.5 * rho**2)  # ρ e^{−ρ²/2} dρ
    eta = rho[..., None] * d[:, None, :]  # [n_dir, n_r, 2]
    p_minus_m = eta @ Lp.T
    inner = _disk_mass(m[2:] + p_minus_m @ gain.T, cond, angles)  # [n_dir, n_r]
    return float(np.clip(np.sum(weight * inner) / angles, 0.0, 1.0))
