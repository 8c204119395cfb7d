"""The exact Hessian of ``L_θ(Y)`` by the second-order adjoint of the filter recursion (SPEC §4, §7b).

Why. ``∇²_θ L_θ(Y)`` is what the Newton step (SPEC §7b) and the information update (SPEC §7)
need. Forward-over-reverse through the whole ``mapaccum`` graph (:mod:`.graphs`) pushes every
one of the ``K·p`` directions through the full adjoint of the scan in casadi's virtual machine:
0.4–0.8 s per Hessian at K = 30, N = 10, which made it most of an EM iteration.

How. The filter is a recursion ``s_{k+1} = f_k(s_k, θ_k)`` on the state ``s_k = (m_k^1..m_k^N, P_k)``
with ``L = Σ_k ℓ_k(s_k, θ_k)``. With the adjoints ``λ_k = ∇_s ℓ_k + (∂f_k/∂s)ᵀ λ_{k+1}``
(``λ_{K+1} = 0``) and the sensitivities ``T_k = ∂s_k/∂θ`` (``T_{k+1} = ∂f_k/∂s T_k + ∂f_k/∂θ_k E_k``),

    ∇_{θ_k} L = ∇_θ ℓ_k + (∂f_k/∂θ_k)ᵀ λ_{k+1},
    ∇²_θ L   = Σ_k Z_kᵀ ∇²_{(s_k, θ_k)} [ℓ_k + λ_{k+1}ᵀ f_k] Z_k,    Z_k = [T_k; E_k]

(the reduced Hessian of the Lagrangian; Nocedal and Wright 2006, §18.3; Griewank and Walther
2008, ch. 5). It is exact, not an approximation. The sequences share ``P_k`` and are otherwise
independent, so every casadi derivative is of *one* sequence's step (``nx + nx² + p`` inputs),
mapped over the K·N pairs (k, n) in one call; the recursions and the assembly are dense NumPy.
The cost is linear in N and quadratic in K (the Hessian itself has ``(K·p)²`` entries).

The per-step kernels are those of the symbolic graphs (:func:`.kernels.kf_step_sx` on the
closed loop of :func:`.kernels.closed_loop_sx`), so the result equals the graphs'
:attr:`~.graphs.SymbolicInference.loglik_hess` to rounding; the tests check it.
"""

from __future__ import annotations

from functools import lru_cache

import casadi as ca
import numpy as np

from ..casadi_buffers import BufferedCall
from ..controllers import theta_step_layout
from ..errors import UsageError
from .kernels import closed_loop_sx, kf_step_sx
from .lgssm import TVLGModel
from .packing import model_layout, pack_model, pack_sequences


class FilterHessian:
    """``L_θ(Y)``, its gradient and its exact Hessian for one shape ``(K, nx, nu, ny)``, any N.

    Obtain instances through :func:`filter_hessian` (cached per shape). Building the per-step
    derivative Functions takes a fraction of a second; they are independent of N.
    """

    def __init__(self, K: int, nx: int, nu: int, ny: int):
        self.K, self.nx, self.nu, self.ny = K, nx, nu, ny
        self.theta_layout = theta_step_layout(nx, nu)
        p = self.p = self.theta_layout.size
        n_mod = model_layout(nx, nu, ny).size
        m = ca.SX.sym("m", nx)
        Pv = ca.SX.sym("P", nx * nx)
        th = ca.SX.sym("theta_k", p)
        mod = ca.SX.sym("model_k", n_mod)
        y = ca.SX.sym("y_k", ny)
        lam_m = ca.SX.sym("lambda_m", nx)
        lam_P = ca.SX.sym("lambda_P", nx * nx)
        P = ca.reshape(Pv, nx, nx)
        Gamma, Pi = closed_loop_sx(th, mod, nx, nu, ny)
        A, b, C, d = Gamma[:nx, :nx], Gamma[:nx, nx], Gamma[nx:, :nx], Gamma[nx:, nx]
        Q, S, R = Pi[:nx, :nx], Pi[:nx, nx:], Pi[nx:, nx:]
        _, _, mp, Pp, _, _, ll = kf_step_sx(m, P, y, A, b, C, d, Q, R, S)
        Ppv = ca.vec(Pp)
        z_seq = ca.vertcat(m, Pv, th)  # one sequence's step: (m, vec P, θ_k)
        z_cov = ca.vertcat(Pv, th)  # the shared covariance step: (vec P, θ_k)
        opts = {"cse": True}
        # one sequence: m_{k+1|k}, ℓ_k and their first derivatives in (m, P, θ_k)
        self._seq = ca.Function("seq_step", [m, Pv, th, mod, y],
                                [mp, ll, ca.densify(ca.jacobian(mp, z_seq)), ca.gradient(ll, z_seq)], opts)
        # the covariance recursion: P_{k+1|k} and its Jacobian in (P, θ_k) (data-free)
        self._cov = ca.Function("cov_step", [Pv, th, mod], [Ppv, ca.densify(ca.jacobian(Ppv, z_cov))], opts)
        # second order: the Hessians of the stage Lagrangians
        H_seq, _ = ca.hessian(ll + ca.dot(lam_m, mp), z_seq)
        H_cov, _ = ca.hessian(ca.dot(lam_P, Ppv), z_cov)
        self._seq_hess = ca.Function("seq_hess", [m, Pv, th, mod, y, lam_m], [ca.densify(H_seq)], opts)
        self._cov_hess = ca.Function("cov_hess", [Pv, th, mod, lam_P], [ca.densify(H_cov)], opts)
        self._maps: dict = {}

    def _mapped(self, name: str, n: int, shared=()) -> BufferedCall:
        """``name`` mapped over ``n`` columns; the inputs ``shared`` are given once, not repeated."""
        key = (name, n, tuple(shared))
        if key not in self._maps:
            fn = getattr(self, name)
            self._maps[key] = BufferedCall(fn.map(f"{fn.name()}_{n}", "serial", n, list(shared), []))
        return self._maps[key]

    def __call__(self, theta, model: TVLGModel, y, m1=None, P1=None, index=None):
        """Return ``(L, ∇L, ∇²L)`` of the closed-loop filter likelihood (summed over the sequences).

        Parameters
        ----------
        theta : [K·p] or a controller
        model : TVLGModel of this shape
        y : [K, ny] or [N, K, ny] measurement sequences
        m1, P1 : initial mean and covariance (default: the model's)
        index : positions in ``θ`` of the parameters to differentiate in (default: all); the
            gradient is ``∇L[index]`` and the Hessian the principal block ``∇²L[index][:, index]``.
            Only these directions are propagated, so a smaller block is cheaper.
        """
        K, nx, p = self.K, self.nx, self.p
        theta = np.asarray(theta.to_theta() if hasattr(theta, "to_theta") else theta, dtype=float).reshape(-1)
        if theta.size != K * p:
            raise UsageError(f"theta must have {K * p} entries for K={K}, nx={nx}, nu={self.nu}; got {theta.size}")
        if (model.K, model.nx, model.nu, model.ny) != (K, nx, self.nu, self.ny):
            raise UsageError(f"model (K, nx, nu, ny) = {(model.K, model.nx, model.nu, model.ny)} does not match "
                             f"{(K, nx, self.nu, self.ny)}")
        Y = pack_sequences(y)  # [ny, K·N], time-major
        if Y.shape[0] != self.ny or Y.shape[1] % K:
            raise UsageError(f"y must hold sequences of shape (K, ny) = ({K}, {self.ny}); got {np.shape(y)}")
        N = Y.shape[1] // K
        index = np.arange(K * p) if index is None else np.asarray(index, dtype=int)
        Theta = theta.reshape(K, p).T  # [p, K]
        Mod = pack_model(model)
        m1 = np.asarray(model.x1_mean if m1 is None else m1, float).reshape(nx)
        P1 = np.asarray(model.x1_cov if P1 is None else P1, float)

        # -- forward: the states, the first derivatives (each step one mapped call over N) ------
        seq, cov = self._mapped("_seq", N, shared=(1, 2, 3)), self._mapped("_cov", 1)
        M = np.empty((K, nx, N))
        Pv = np.empty((K, nx * nx))
        Jm = np.empty((K, N, nx, nx + nx * nx + p))
        gl = np.empty((K, N, nx + nx * nx + p))
        JP = np.empty((K, nx * nx, nx * nx + p))
        L = 0.0
        Mk, Pk = np.repeat(m1[:, None], N, axis=1), P1.reshape(-1, order="F")
        for k in range(K):
            M[k], Pv[k] = Mk, Pk
            th_k, mod_k = Theta[:, k], Mod[:, k]
            mp, ll, J, g = seq(Mk, Pk, th_k, mod_k, Y[:, k * N:(k + 1) * N])
            Pp, JPk = cov(Pk, th_k, mod_k)
            L += float(np.sum(ll))
            Jm[k] = J.reshape(nx, N, -1).transpose(1, 0, 2)
            gl[k] = g.T
            JP[k] = JPk
            Mk, Pk = mp, Pp.reshape(-1)
        nm, nP = nx, nx * nx
        sm, sP, sth = slice(0, nm), slice(nm, nm + nP), slice(nm + nP, nm + nP + p)

        # -- backward: adjoints and the gradient ---------------------------------------------
        lam_m = np.zeros((K + 1, N, nx))
        lam_P = np.zeros((K + 1, nP))
        grad = np.empty((K, p))
        for k in reversed(range(K)):
            lm1, lP1 = lam_m[k + 1], lam_P[k + 1]
            back = gl[k] + np.einsum("nia,ni->na", Jm[k], lm1)  # ∇ℓ + (∂m'/∂z)ᵀ λ_m, per sequence
            lam_m[k] = back[:, sm]
            lam_P[k] = back[:, sP].sum(0) + JP[k][:, :nP].T @ lP1
            grad[k] = back[:, sth].sum(0) + JP[k][:, nP:].T @ lP1
        grad = grad.reshape(-1)[index]

        # -- second order: the stage Lagrangians' Hessians, all (k, n) in one call --------------
        cols = lambda A: np.ascontiguousarray(A)  # noqa: E731
        Hs = self._mapped("_seq_hess", K * N)(
            cols(M.transpose(1, 0, 2).reshape(nx, K * N)), cols(np.repeat(Pv, N, axis=0).T),
            cols(np.repeat(Theta, N, axis=1)), cols(np.repeat(Mod, N, axis=1)), Y,
            cols(lam_m[1:].reshape(K * N, nx).T))[0]
        nz = nm + nP + p
        Ws = Hs.reshape(nz, K, N, nz).transpose(1, 2, 0, 3)  # [K, N, nz, nz]
        Hc = self._mapped("_cov_hess", K)(cols(Pv.T), Theta, Mod, cols(lam_P[1:].T))[0]
        Wc = Hc.reshape(nP + p, K, nP + p).transpose(1, 0, 2)  # [K, nP+p, nP+p]

        # -- the reduced Hessian: forward sensitivities T_k, assembled stage by stage -------------
        n = index.size
        step_of, local = np.divmod(index, p)
        if np.any(np.diff(step_of) < 0):
            raise UsageError("index must list the parameters in time order (as θ does)")
        Tm = np.zeros((N, nx, n))
        TP = np.zeros((nP, n))
        H = np.zeros((n, n))
        for k in range(K):
            c = int(np.searchsorted(step_of, k, side="right"))  # directions of steps ≤ k: the rest are 0
            own = np.flatnonzero(step_of[:c] == k)
            if c == 0:
                continue
            tm, tP = Tm[:, :, :c], TP[:, :c]
            E = np.zeros((p, c))
            E[local[own], own] = 1.0
            Za = np.vstack([tP, E])  # the shared rows (P, θ_k)
            W = Ws[k]
            Wmm, Wma, Waa = W[:, sm, sm], W[:, sm, nm:], W[:, nm:, nm:]
            X = np.einsum("nij,njc->nic", Wmm, tm)
            Hk = tm.reshape(N * nx, c).T @ X.reshape(N * nx, c)
            cross = np.einsum("nic,nia->ca", tm, Wma) @ Za
            Hk += cross + cross.T
            Wa = Waa.sum(0)
            Wa += Wc[k]
            Hk += Za.T @ Wa @ Za
            H[:c, :c] += Hk
            # T_{k+1} = ∂f/∂s T_k + ∂f/∂θ_k E_k
            J = Jm[k]
            Tm[:, :, :c] = (np.einsum("nij,njc->nic", J[:, :, sm], tm) + np.einsum("nia,ac->nic", J[:, :, nm:], Za))
            TP[:, :c] = JP[k] @ Za
        H = 0.5 * (H + H.T)
        return L, grad, H


@lru_cache(maxsize=None)
def _cached(K, nx, nu, ny) -> FilterHessian:
    return FilterHessian(K, nx, nu, ny)


def filter_hessian(K: int, nx: int, nu: int, ny: int) -> FilterHessian:
    """Return the cached :class:`FilterHessian` of a shape (built once per process)."""
    for name, v in (("K", K), ("nx", nx), ("nu", nu), ("ny", ny)):
        if int(v) != v or v < 1:
            raise UsageError(f"{name} must be a positive integer, got {v}")
    return _cached(int(K), int(nx), int(nu), int(ny))
