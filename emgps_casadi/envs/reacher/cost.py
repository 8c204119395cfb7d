"""The Reacher's cost as CasADi functions and its local quadratic expansion (SPEC §12).

Per step ``ℓ(x, u; t) = ‖p(q) − t‖² + ρ‖u‖²``, at the end ``ℓ_K(x; t) = w_K‖p(q) − t‖² +
v_K‖q̇‖²``, with ``p`` the fingertip. Both are sums of squares ``‖r(y)‖²``, so the
Gauss–Newton Hessian ``2 JᵀJ`` (``J = ∂r/∂y``) is PSD; the exact Hessian adds
``2 Σ r_i ∇²r_i`` and may be indefinite far from the target. Expansions are returned in
absolute coordinates, ``ℓ(y) ≈ ½ yᵀ C y + cᵀ y + const`` with ``y = [x; u]`` (``y = x`` at the
end), the form of ``trajopt.kl_lqr.quadratic_cost_terms``.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import NamedTuple

import casadi as ca
import numpy as np

from ...errors import UsageError, check_nonnegative, finite_array
from .model import ReacherGeometry, fingertip_expr, reacher_geometry

NX, NU = 4, 2


class CostFunctions(NamedTuple):
    """The CasADi Functions of one set of cost constants.

    ``running(x, u, t) -> l``, ``final(x, t) -> l``; their expansions are
    :class:`~emgps_casadi.casadi_cost.CasadiCost`'s, of the residuals.
    """

    running: ca.Function
    final: ca.Function
    running_residual: ca.Function
    """``(x, u, t) -> r`` with ``ℓ = ‖r‖²``."""
    final_residual: ca.Function
    """``(x, t) -> r`` with ``ℓ_K = ‖r‖²``."""


@functools.lru_cache(maxsize=32)
def cost_functions(rho: float, w_K: float, v_K: float, geometry: ReacherGeometry) -> CostFunctions:
    """Build the cost's CasADi Functions once per set of constants (cached)."""
    x, u, t = ca.SX.sym("x", NX), ca.SX.sym("u", NU), ca.SX.sym("target", 2)
    e = fingertip_expr(x, geometry) - t
    r_run = ca.vertcat(e, np.sqrt(rho) * u)
    r_fin = ca.vertcat(np.sqrt(w_K) * e, np.sqrt(v_K) * x[2:4])
    running = ca.Function("reacher_running_cost", [x, u, t], [ca.sumsqr(r_run)], ["x", "u", "target"], ["l"])
    final = ca.Function("reacher_final_cost", [x, t], [ca.sumsqr(r_fin)], ["x", "target"], ["l"])
    run_res = ca.Function("reacher_running_residual", [x, u, t], [r_run], ["x", "u", "target"], ["r"])
    fin_res = ca.Function("reacher_final_residual", [x, t], [r_fin], ["x", "target"], ["r"])
    return CostFunctions(running, final, run_res, fin_res)


def _batch(name: str, value, n: int) -> tuple[np.ndarray, bool]:
    """``value`` as ``[N, n]`` finite floats, and whether it was a single vector."""
    a = finite_array(name, value)
    single = a.ndim == 1
    a = np.atleast_2d(a)
    if a.ndim != 2 or a.shape[1] != n:
        raise UsageError(f"{name} must have shape ({n},) or (N, {n}), got {np.shape(value)}")
    return a, single


def _target(target) -> np.ndarray:
    return finite_array("target", np.ravel(target), shape=(2,))


@dataclass(frozen=True)
class ReacherCost:
    """The Reacher's cost (SPEC §12 defaults: ρ = 1e-3, w_K = 10, v_K = 1e-3)."""

    rho: float = 1e-3
    w_K: float = 10.0
    v_K: float = 1e-3
    geometry: ReacherGeometry | None = None

    def __post_init__(self):
        for name in ("rho", "w_K", "v_K"):
            v = check_nonnegative(name, getattr(self, name))
            object.__setattr__(self, name, float(v))
        if self.rho <= 0:
            # Quu = 2ρI must be positive definite for the LQR solves
            raise UsageError(f"rho: must be positive, got {self.rho}")
        if self.geometry is None:
            object.__setattr__(self, "geometry", reacher_geometry())

    @property
    def functions(self) -> CostFunctions:
        return cost_functions(self.rho, self.w_K, self.v_K, self.geometry)

    def for_target(self, target, hessian: str = "gauss-newton"):
        """Return this cost with ``target`` bound, as a :class:`~emgps_casadi.casadi_cost.CasadiCost` (the task protocol's cost)."""
        from ...casadi_cost import CasadiCost

        f = self.functions
        return CasadiCost(f.running_residual, f.final_residual, params=_target(target), least_squares=True,
                          hessian=hessian)

    def running(self, x, u, target):
        """``ℓ(x, u; t)`` for one ``(x, u)`` (a float) or a batch ``[N, 4], [N, 2]`` (an array ``[N]``)."""
        X, single = _batch("x", x, NX)
        U, _ = _batch("u", u, NU)
        if U.shape[0] != X.shape[0]:
            raise UsageError(f"x and u must have as many rows, got {X.shape[0]} and {U.shape[0]}")
        t = _target(target)
        out = np.asarray(self.functions.running(X.T, U.T, t)).ravel()  # CasADi maps over the columns
        return float(out[0]) if single else out

    def final(self, x, target):
        """``ℓ_K(x; t)`` for one state (a float) or a batch ``[N, 4]`` (an array ``[N]``)."""
        X, single = _batch("x", x, NX)
        t = _target(target)
        out = np.asarray(self.functions.final(X.T, t)).ravel()
        return float(out[0]) if single else out

    def expand_running(self, x, u, target, hessian: str = "gauss-newton"):
        """Return ``(C, c, const)`` with ``ℓ ≈ ½ yᵀ C y + cᵀ y + const`` around ``(x̄, ū)``, ``y = [x; u]``.

        One point gives ``C [6, 6], c [6], const`` (a float); a batch ``[K, 4], [K, 2]`` gives
        ``C [K, 6, 6], c [K, 6], const [K]``.
        """
        X, single = _batch("x", x, NX)
        U, _ = _batch("u", u, NU)
        if U.shape[0] != X.shape[0]:
            raise UsageError(f"x and u must have as many rows, got {X.shape[0]} and {U.shape[0]}")
        C, c, const = self._expand("running", np.hstack([X, U]), _target(target), hessian)
        return (C[0], c[0], float(const[0])) if single else (C, c, const)

    def expand_final(self, x, target, hessian: str = "gauss-newton"):
        """Return ``(C [4, 4], c [4], const)``, ``ℓ_K ≈ ½ xᵀ C x + cᵀ x + const`` around ``x̄`` (batches too)."""
        X, single = _batch("x", x, NX)
        C, c, const = self._expand("final", X, _target(target), hessian)
        return (C[0], c[0], float(const[0])) if single else (C, c, const)

    def _expand(self, which: str, Y: np.ndarray, t: np.ndarray, hessian: str):
        # CasadiCost's expansion functions of the residuals (built once per Hessian), mapped over the rows
        f = getattr(self.for_target(t, hessian)._expanders, which)
        n, N = Y.shape[1], Y.shape[0]
        Cs, cs, ks = f(Y.T, t)  # one call over the columns: C comes as [n, N·n]
        return np.asarray(Cs).reshape(n, N, n).transpose(1, 0, 2), np.asarray(cs).T, np.asarray(ks).ravel()
