"""Any cost given as CasADi functions, with its exact local quadratic expansion (SPEC §12).

A task that is not the point mass states its cost as ``ℓ(x, u; p)`` per step and ``ℓ_K(x; p)``
at the end (``p``: constants such as a condition's target). :class:`CasadiCost` evaluates it on
rollouts and expands it to second order around a mean trajectory with CasADi's derivatives:
the exact Hessian, or for a least-squares cost ``ℓ = ‖r‖²`` the Gauss–Newton ``2 JᵀJ``, which
is PSD and so always gives EM's pseudo-observations (SPEC §6) their full linear term. The
expansion functions are built once per cost function and Hessian and mapped over the steps.
"""

from __future__ import annotations

from typing import NamedTuple

import casadi as ca
import numpy as np

from .config import HESSIANS
from .costs import QuadraticExpansion
from .errors import UsageError, finite_array


class _Expanders(NamedTuple):
    running: ca.Function
    """``(y [n], p) -> (C [n, n], c [n], const)``."""
    final: ca.Function | None
    """``(x [nx], p) -> (C, c, const)``."""


_BUILT: dict[tuple, tuple] = {}  # (id of the functions, kind, hessian) -> (functions kept alive, expanders)


def _quadratic(name: str, z, value, grad, hess, p) -> ca.Function:
    H = 0.5 * (hess + hess.T)
    c = grad - ca.mtimes(H, z)
    const = value - ca.dot(grad, z) + 0.5 * ca.dot(z, ca.mtimes(H, z))
    return ca.Function(name, [z, p], [H, c, const], ["y", "p"], ["C", "c", "const"])


def _expander(name: str, f: ca.Function, z, args, p, least_squares: bool, hessian: str) -> ca.Function:
    out = f(*args, p) if f.n_in() == len(args) + 1 else f(*args)
    if least_squares:
        r = out
        J = ca.jacobian(r, z)
        value, grad = ca.sumsqr(r), 2.0 * ca.mtimes(J.T, r)
        hess = 2.0 * ca.mtimes(J.T, J) if hessian == "gauss-newton" else ca.hessian(ca.sumsqr(r), z)[0]
    else:
        value = out
        hess, grad = ca.hessian(value, z)
    return _quadratic(name, z, value, grad, hess, p)


def _check_function(name: str, f, n_args: int, sizes: tuple[int, ...]) -> None:
    if not isinstance(f, ca.Function):
        raise UsageError(f"{name}: expected a casadi.Function, got {type(f).__name__}")
    if f.n_in() not in (n_args, n_args + 1) or f.n_out() != 1:
        raise UsageError(f"{name}: expected {n_args} inputs (and optionally the parameters p) and one output, "
                         f"got {f.n_in()} inputs and {f.n_out()} outputs")
    for i, n in enumerate(sizes):
        if f.size_in(i) != (n, 1):
            raise UsageError(f"{name}: input {i} ({f.name_in(i)}) must be a column of {n}, got shape {f.size_in(i)}")


class CasadiCost:
    """A task's cost ``ℓ(x, u; p)``, ``ℓ_K(x; p)`` from CasADi functions (SPEC §12).

    Parameters
    ----------
    running : ``casadi.Function`` ``(x [nx], u [nu][, p]) -> ℓ`` (a scalar), or with
        ``least_squares`` the residual ``r`` (a column) with ``ℓ = ‖r‖²``.
    final : the same for the final state ``(x [nx][, p])``; ``None`` for no final term.
    params : the value of ``p`` (e.g. the condition's target); ``None`` when the functions take none.
    least_squares : the functions return residuals.
    hessian : ``"gauss-newton"`` (least squares only; PSD) or ``"exact"``.

    ``stage_costs(states [..., K+1, nx], actions [..., K, nu])`` counts ``ℓ_K(x_{K+1})`` in the last step.
    """

    def __init__(self, running: ca.Function, final: ca.Function | None = None, params=None, *,
                 least_squares: bool = False, hessian: str | None = None):
        if hessian is None:
            hessian = "gauss-newton" if least_squares else "exact"
        if hessian not in HESSIANS:
            raise UsageError(f"hessian: unknown value {hessian!r} (choose from {', '.join(HESSIANS)})")
        if hessian == "gauss-newton" and not least_squares:
            raise UsageError("hessian 'gauss-newton' needs a least-squares cost (least_squares=True, functions "
                             "returning the residual r with ℓ = ‖r‖²)")
        if not isinstance(running, ca.Function) or running.n_in() < 2:
            raise UsageError(f"running: expected a casadi.Function of (x, u[, p]), got {running!r}")
        self.nx, self.nu = running.size1_in(0), running.size1_in(1)
        _check_function("running", running, 2, (self.nx, self.nu))
        if final is not None:
            _check_function("final", final, 1, (self.nx,))
        for name, f, n in (("running", running, 2), ("final", final, 1)):
            if f is not None and not least_squares and f.size_out(0) != (1, 1):
                raise UsageError(f"{name}: must return a scalar cost, got shape {f.size_out(0)} "
                                 "(a residual needs least_squares=True)")
        n_p = max((f.size1_in(n) for f, n in ((running, 2), (final, 1)) if f is not None and f.n_in() == n + 1),
                  default=0)
        self.params = np.zeros(n_p) if params is None else finite_array("params", params).reshape(-1)
        if self.params.size != n_p:
            raise UsageError(f"params: the cost functions take {n_p} finite parameters, got {params!r}")
        self.running, self.final = running, final
        self.least_squares, self.hessian = bool(least_squares), hessian
        self._expanders = self._build()

    def _build(self) -> _Expanders:
        key = (id(self.running), id(self.final), self.least_squares, self.hessian)
        if key not in _BUILT:
            p = ca.MX.sym("p", self.params.size)
            y = ca.MX.sym("y", self.nx + self.nu)
            run = _expander("running_expansion", self.running, y, (y[:self.nx], y[self.nx:]), p,
                            self.least_squares, self.hessian)
            fin = None
            if self.final is not None:
                x = ca.MX.sym("x", self.nx)
                fin = _expander("final_expansion", self.final, x, (x,), p, self.least_squares, self.hessian)
            # the functions stay referenced, so their ids are not reused by others
            _BUILT[key] = ((self.running, self.final), _Expanders(run, fin))
        return _BUILT[key][1]

    def _call(self, f: ca.Function, *cols):
        args = list(cols) + ([self.params] if f.n_in() == len(cols) + 1 else [])
        out = np.asarray(f(*args))
        return np.sum(out**2, axis=0) if self.least_squares else out.reshape(-1)

    def stage_costs(self, states, actions) -> np.ndarray:
        """Return ``ℓ`` per step, ``[..., K]``; the last step also counts ``ℓ_K(x_{K+1})``."""
        X, U = np.asarray(states, dtype=float), np.asarray(actions, dtype=float)
        if X.shape[-1] != self.nx or U.shape[-1] != self.nu or X.shape[:-2] != U.shape[:-2] \
                or X.shape[-2] != U.shape[-2] + 1:
            raise UsageError(f"states [..., K+1, {self.nx}] and actions [..., K, {self.nu}] expected, "
                             f"got {X.shape} and {U.shape}")
        lead, K = U.shape[:-2], U.shape[-2]
        Xs, Us = X[..., :-1, :].reshape(-1, self.nx), U.reshape(-1, self.nu)
        out = self._call(self.running, Xs.T, Us.T).reshape(lead + (K,))
        if self.final is not None:
            out[..., -1] += self._call(self.final, X[..., -1, :].reshape(-1, self.nx).T).reshape(lead)
        return out

    def expand(self, states, actions):
        """Return the expansion around ``X̄ [K+1, nx], Ū [K, nu]``: a :class:`QuadraticExpansion` and the final ``(C, c, const)``."""
        X, U = finite_array("states", states), finite_array("actions", actions, ndim=2)
        K, n = U.shape[0], self.nx + self.nu
        if X.shape != (K + 1, self.nx) or U.shape != (K, self.nu):
            raise UsageError(f"expand: states [K+1, {self.nx}] and actions [K, {self.nu}] expected, got {X.shape} "
                             f"and {U.shape}")
        Cs, cs, ks = self._expanders.running(np.hstack([X[:-1], U]).T, self.params)
        C = np.asarray(Cs).reshape(n, K, n).transpose(1, 0, 2)
        running = QuadraticExpansion(C, np.asarray(cs).T.copy(), np.asarray(ks).reshape(-1), n)
        final = None
        if self._expanders.final is not None:
            Cf, cf, kf = self._expanders.final(X[-1], self.params)
            final = (np.asarray(Cf), np.asarray(cf).reshape(-1), float(kf))
        return running, final
