"""The exact Hessian of the closed-form expected cost, by the second-order adjoint of the moment recursion.

The oracle's objective (:mod:`.reference`) is ``J(w) = Σ_k E Y_k(s_k, w_k)`` with the moments
``s_k = (m_k, vec P_k)`` propagated by ``s_{k+1} = f(s_k, w_k)``, ``w_k = (vec F_k, e_k)``. As for
the filter likelihood (:mod:`emgps_casadi.inference.filter_hessian`), with the adjoints
``λ_k = ∇_s EY_k + (∂f/∂s)ᵀ λ_{k+1}`` and the sensitivities ``T_k = ∂s_k/∂w``,

    ∇²J = Σ_k Z_kᵀ ∇²_{(s_k, w_k)} [EY_k + λ_{k+1}ᵀ f(s_k, w_k)] Z_k,    Z_k = [T_k; E_k],

exact, from per-step casadi derivatives (one mapped call) and dense NumPy recursions. It replaces
the Hessian of the expanded single-shooting graph, which took 7 s to build at K = 30 and is dense
anyway; :class:`OracleHessian` hands it to IPOPT as ``hess_lag``.
"""

from __future__ import annotations

from typing import NamedTuple

import casadi as ca
import numpy as np

from ..casadi_buffers import BufferedCall


class MomentHessian:
    """``J``, ``∇J`` and ``∇²J`` of ``step`` (``(m, P, J, vec F, e, par) -> (m', P', J')``) chained over K steps."""

    def __init__(self, step: ca.Function, K: int, nx: int, nu: int, n_par: int):
        self.K, self.nx, self.nu, self.n_par = K, nx, nu, n_par
        ns, nw = nx + nx * nx, nu * nx + nu
        self.ns, self.nw = ns, nw
        s, w, par, lam = ca.SX.sym("s", ns), ca.SX.sym("w", nw), ca.SX.sym("par", n_par), ca.SX.sym("lambda", ns)
        m_n, P_n, EY = step(s[:nx], ca.reshape(s[nx:], nx, nx), 0, w[:nu * nx], w[nu * nx:], par)
        s_n = ca.vertcat(m_n, ca.vec(P_n))
        z = ca.vertcat(s, w)
        opts = {"cse": True}
        self._first = BufferedCall(ca.Function("moment_first", [s, w, par], [
            s_n, EY, ca.densify(ca.jacobian(s_n, z)), ca.densify(ca.gradient(EY, z))], opts))
        H, _ = ca.hessian(EY + ca.dot(lam, s_n), z)
        self._second = BufferedCall(ca.Function("moment_second", [s, w, par, lam], [ca.densify(H)], opts).map(K))

    def split(self, p: np.ndarray):
        """Return ``(par [n_par, K], m1, P1)`` from the NLP parameter vector ``(vec par, m1, vec P1)``."""
        K, nx, n = self.K, self.nx, self.n_par * self.K
        p = np.asarray(p, float).ravel()
        return p[:n].reshape(self.n_par, K, order="F"), p[n:n + nx], p[n + nx:].reshape(nx, nx, order="F")

    def __call__(self, x: np.ndarray, p: np.ndarray):
        """Return ``(J, ∇J, ∇²J)`` at ``x = col_k(vec F_k, e_k)`` for the parameters ``p``."""
        K, ns, nw = self.K, self.ns, self.nw
        par, m1, P1 = self.split(p)
        W = np.asarray(x, float).reshape(K, nw).T  # [nw, K]
        S = np.empty((K, ns))
        Jz = np.empty((K, ns, ns + nw))
        gz = np.empty((K, ns + nw))
        J = 0.0
        s = np.concatenate([m1, P1.reshape(-1, order="F")])
        for k in range(K):
            S[k] = s
            s, EY, Jz[k], g = self._first(s, W[:, k], par[:, k])
            s = s.ravel()
            gz[k] = g.ravel()
            J += float(EY[0, 0])
        lam = np.zeros((K + 1, ns))
        grad = np.empty((K, nw))
        for k in reversed(range(K)):
            back = gz[k] + Jz[k].T @ lam[k + 1]
            lam[k], grad[k] = back[:ns], back[ns:]
        Ws = self._second(S.T, W, par, lam[1:].T)[0]
        Ws = Ws.reshape(ns + nw, K, ns + nw).transpose(1, 0, 2)
        n = K * nw
        H = np.zeros((n, n))
        T = np.zeros((ns, n))
        for k in range(K):
            c = (k + 1) * nw  # directions of steps ≤ k; the rest are zero here
            Z = np.zeros((ns + nw, c))
            Z[:ns] = T[:, :c]
            Z[ns:, k * nw:c] = np.eye(nw)
            H[:c, :c] += Z.T @ Ws[k] @ Z
            T[:, :c] = Jz[k] @ Z
        return J, grad.reshape(-1), 0.5 * (H + H.T)


class OracleHessian(ca.Callback):
    """IPOPT's ``hess_lag`` for an unconstrained ``min J``: ``(x, p, λ_f, λ_g) -> triu(λ_f ∇²J)``."""

    def __init__(self, hessian: MomentHessian, n_p: int):
        ca.Callback.__init__(self)
        self.hessian, self.n = hessian, hessian.K * hessian.nw
        self.n_p = n_p
        self._rows, self._cols = np.tril_indices(self.n)  # of Hᵀ: the upper triangle, column-major
        self.construct("oracle_hess", {})

    def get_n_in(self):
        return 4

    def get_n_out(self):
        return 1

    def get_sparsity_in(self, i):
        return [ca.Sparsity.dense(self.n, 1), ca.Sparsity.dense(self.n_p, 1), ca.Sparsity.dense(1, 1),
                ca.Sparsity(0, 1)][i]

    def get_sparsity_out(self, i):
        return ca.Sparsity.upper(self.n)

    def eval(self, arg):
        _, _, H = self.hessian(np.asarray(arg[0]).ravel(), np.asarray(arg[1]).ravel())
        H = float(arg[2]) * H
        return [ca.DM(ca.Sparsity.upper(self.n), H.T[self._rows, self._cols])]


class MomentNLP(NamedTuple):
    """IPOPT over ``x = col_k(vec F_k, e_k)`` of a chained moment step, with its parts."""

    solver: ca.Function
    """``nlpsol`` with ``p = (vec par [n_par, K], m_1, vec P_1)``."""
    cost: ca.Function
    """``(x, p) -> J``."""
    hessian: MomentHessian
    hess_lag: OracleHessian
    """Kept here: the solver holds the callback by reference only."""


def moment_nlp(name: str, step: ca.Function, n_par: int, K: int, nx: int, nu: int, ipopt: dict) -> MomentNLP:
    """Return the NLP ``min_x J`` of ``step`` chained over ``K`` steps, its Hessian by the second-order adjoint.

    ``ipopt`` holds IPOPT's options without the prefix (``{"tol": 1e-12, "max_iter": 500}``).
    Build it once per shape and reuse it: it takes a fraction of a second, the expanded
    single-shooting Hessian it replaces 7 s at K = 30.
    """
    nF = nu * nx
    x = ca.MX.sym("x", (nF + nu) * K)
    X = ca.reshape(x, nF + nu, K)
    par = ca.MX.sym("par", n_par, K)
    m1, P1 = ca.MX.sym("m1", nx), ca.MX.sym("P1", nx, nx)
    _, _, J = step.mapaccum(f"{name}_moments", K, 3, {})(m1, P1, 0, X[:nF, :], X[nF:, :], par)
    p = ca.vertcat(ca.vec(par), m1, ca.vec(P1))
    hessian = MomentHessian(step, K, nx, nu, n_par)
    hess_lag = OracleHessian(hessian, p.numel())
    options = {"hess_lag": hess_lag, "print_time": False, "ipopt.print_level": 0, "ipopt.sb": "yes",
               **{f"ipopt.{k}": v for k, v in ipopt.items()}}
    solver = ca.nlpsol(name, "ipopt", {"x": x, "p": p, "f": J[-1]}, options)
    return MomentNLP(solver, ca.Function(f"{name}_expected_cost", [x, p], [J[-1]]), hessian, hess_lag)
