"""The exact Hessian of the identification likelihood by the second-order adjoint (SPEC §2.5).

Why. IPOPT's exact Hessian of the likelihood graph of :mod:`.likelihood`, by casadi's
forward-over-reverse, pushes each of the 52 parameter directions separately through every
matrix node of the ``K + 1`` filter steps: about 40 ms per Hessian at K = 30, N = 20, nearly
all of a fit's time (the likelihood and its gradient take 0.2 and 0.6 ms).

How. The filter is a recursion on ``(m_k^1..m_k^N, P_k)`` whose covariance part does not depend
on the data. With the innovation ``e = x̃_k − m_k``, ``Σ_k = (P_k + R)⁻¹`` and the filtered mean
``f = x̃_k − R Σ_k e``, a step is ``ℓ_k = −½ (N log det(P_k + R) + Σ_n eᵀ Σ_k e)``,
``m_{k+1} = A f + B u_k + c``, ``P_{k+1} = A (R − R Σ_k R) Aᵀ + Q``. With the adjoints ``λ`` of the
means and ``Λ`` of the covariance, and the first-order sensitivities of ``m`` and ``P`` in θ, the
Hessian is the sum over the steps of each stage Lagrangian's second derivative along those
sensitivities (the reduced Hessian; Nocedal and Wright 2006, §18.3; Griewank and Walther 2008,
ch. 5) — the route of :mod:`emgps_casadi.inference.filter_hessian`. Every stage here is
polynomial in ``(m, Σ, A)`` or a matrix function of ``P``, so its second derivatives are written
out (``dΣ = −Σ dP Σ``, ``d²Σ = Σ dP Σ dP' Σ + Σ dP' Σ dP Σ``) and summed over the rollouts as dense
NumPy products: no symbolic graph, any N and K, the same Hessian to rounding (the tests compare
it with casadi's on the graph of :mod:`.likelihood`).
"""

from __future__ import annotations

import casadi as ca
import numpy as np
from scipy.linalg.lapack import dpotrf, dpotri

from .likelihood import identification_layout, process_noise_log_prior_function, unpack_theta
from ..numerics import LOG_2PI


def _sym(P):
    return 0.5 * (P + np.swapaxes(P, -1, -2))


def _kron_self(M):
    """``M ⊗ M`` (``np.kron`` is ten times slower on these small matrices)."""
    n = M.shape[0]
    return (M[:, None, :, None] * M[None, :, None, :]).reshape(n * n, n * n)


_LOWER: dict = {}


def _inverse_and_logdet(S):
    """``(S⁻¹, log det S)`` of a positive-definite ``S`` from one Cholesky factorisation."""
    c, info = dpotrf(S, lower=1)
    if info == 0:
        Si, info = dpotri(c, lower=1)
    if info != 0:  # S = P + R with R > 0 is positive definite: only a non-finite P gets here
        raise np.linalg.LinAlgError(f"the innovation covariance is not positive definite (LAPACK info {info})")
    lower = _LOWER.get(S.shape[0])
    if lower is None:
        lower = _LOWER[S.shape[0]] = np.tri(S.shape[0], dtype=bool)
    return np.where(lower, Si, Si.T), 2.0 * np.sum(np.log(np.diag(c)))  # LAPACK fills the lower triangle


class IdentificationHessian:
    """``(log-likelihood, gradient, Hessian)`` of :func:`~.likelihood.identification_loglik_function` in θ.

    Parameters
    ----------
    nx, nu : int
    measurement_variance : sequence of nx floats
        The diagonal of the known ``R``.
    """

    def __init__(self, nx: int, nu: int, measurement_variance):
        self.nx, self.nu = nx, nu
        self.r = np.asarray(measurement_variance, dtype=float).reshape(nx)
        lay = self.layout = identification_layout(nx, nu)
        p = self.p = lay.size
        self.iA = np.arange(lay.A.start, lay.A.stop).reshape(nx, nx, order="F")  # θ index of A[i, j]
        self.iB = np.arange(lay.B.start, lay.B.stop).reshape(nx, nu, order="F")
        self.ic = np.arange(lay.c.start, lay.c.stop)
        self.tril = lay.tril
        self.iLQ = lay.LQ.start + np.arange(len(lay.tril[0]))
        self.iLP = lay.LP.start + np.arange(len(lay.tril[0]))
        # dA, dL_Q and dL_P along each direction of θ, [p, nx, nx]
        self.EA = np.zeros((p, nx, nx))
        self.EA[self.iA, np.arange(nx)[:, None], np.arange(nx)[None, :]] = 1.0
        self.ELQ = np.zeros((p, nx, nx))
        self.ELQ[self.iLQ, lay.tril[0], lay.tril[1]] = 1.0
        self.ELP = np.zeros((p, nx, nx))
        self.ELP[self.iLP, lay.tril[0], lay.tril[1]] = 1.0

    def _factor_block(self, Lam):
        """``∂²⟨Λ, L Lᵀ⟩`` over the lower-triangular entries ``(i, j), (k, l)`` of ``L``: ``2 Λ_ik δ_jl``."""
        rows, cols = self.tril
        return 2.0 * Lam[rows[:, None], rows[None, :]] * (cols[:, None] == cols[None, :])

    def __call__(self, theta, observations, actions):
        """Return ``(L, ∇L, ∇²L)`` at ``θ`` for ``observations [N, K+1, nx]`` and ``actions [N, K, nu]``."""
        nx, p, r, lay = self.nx, self.p, self.r, self.layout
        EA, ELQ, iA, iB, ic = self.EA, self.ELQ, self.iA, self.iB, self.ic
        theta = np.asarray(theta, dtype=float).reshape(-1)
        X = np.asarray(observations, dtype=float)
        U = np.asarray(actions, dtype=float)
        N, K1, _ = X.shape
        K = K1 - 1
        A, B, c, Q, m1, P1 = unpack_theta(theta, nx, self.nu)
        LQ = np.zeros((nx, nx))
        LQ[self.tril] = theta[lay.LQ]
        LP = np.zeros((nx, nx))
        LP[self.tril] = theta[lay.LP]
        R = np.diag(r)
        rows = np.arange(nx)[:, None]

        # -- forward: the filter, the sensitivities T = ∂m/∂θ [N, nx, p] and dP = ∂P/∂θ [p, nx, nx] --
        Sig = np.empty((K1, nx, nx))
        Pf = np.empty((K1, nx, nx))
        E = np.empty((K1, N, nx))
        F = np.empty((K1, N, nx))
        T = np.empty((K1, N, nx, p))
        dP = np.empty((K1, p, nx, nx))
        M = np.repeat(m1[None], N, axis=0)
        T[0] = 0.0
        T[0][:, np.arange(nx), lay.m1.start + np.arange(nx)] = 1.0
        dP[0] = (self.ELP.reshape(p * nx, nx) @ LP.T).reshape(p, nx, nx)
        dP[0] += np.swapaxes(dP[0], 1, 2)  # dL Lᵀ + L dLᵀ
        dQ = (ELQ.reshape(p * nx, nx) @ LQ.T).reshape(p, nx, nx)
        dQ += np.swapaxes(dQ, 1, 2)
        P = P1
        loglik = -0.5 * N * K1 * nx * LOG_2PI
        for k in range(K1):
            Si, logdet = _inverse_and_logdet(P + R)
            e = X[:, k] - M
            eS = e @ Si
            loglik -= 0.5 * (N * logdet + np.sum(eS * e))
            Sig[k], E[k], F[k] = Si, e, X[:, k] - eS * r
            Pf[k] = _sym(R - (R @ Si @ R))
            if k == K:
                break
            # row-major vec: vec(M Y Mᵀ) = (M ⊗ M) vec(Y), one product for all directions
            D = -(dP[k].reshape(p, nx * nx) @ _kron_self(Si)).reshape(p, nx, nx)  # dΣ along each direction
            De = (D.reshape(p * nx, nx) @ e.T).reshape(p, nx, N).transpose(2, 1, 0)
            Tn = A @ (r[None, :, None] * (Si @ T[k] - De))  # A df, df = R Σ dm − R dΣ e
            Tn[:, rows, iA] += F[k][:, None, :]  # dA f
            Tn[:, rows, iB] += U[:, k][:, None, :]  # dB u
            Tn[:, np.arange(nx), ic] += 1.0  # dc
            T[k + 1] = Tn
            APf = A @ Pf[k]
            dA_term = (EA.reshape(p * nx, nx) @ APf.T).reshape(p, nx, nx)  # dA Pf Aᵀ
            MA = A @ R
            dP[k + 1] = (-(D.reshape(p, nx * nx) @ _kron_self(MA).T).reshape(p, nx, nx)  # A R dΣ R Aᵀ, sign of dPf
                         + dA_term + np.swapaxes(dA_term, 1, 2) + dQ)
            M = F[k] @ A.T + U[:, k] @ B.T + c
            P = _sym(APf @ A.T + Q)

        # -- backward: the adjoints λ_{k+1} of the means and Λ_{k+1} of the covariance ------------
        lam_next = np.zeros((K1, N, nx))
        Lam_next = np.zeros((K1, nx, nx))
        G = np.empty((K1, nx, nx))
        EM = np.empty((K1, N, nx))
        lam = np.zeros((N, nx))
        Lam = np.zeros((nx, nx))
        for k in reversed(range(K1)):
            lam_next[k], Lam_next[k] = lam, Lam
            mu = (lam @ A) * r  # R Aᵀ λ_{k+1}
            Si = Sig[k]
            G[k] = -0.5 * E[k].T @ E[k] - mu.T @ E[k]  # ∂/∂Σ of the step's rollout terms
            EM[k] = E[k] + mu
            RAL = R @ A.T @ Lam @ A @ R
            Lam = _sym(-0.5 * N * Si - Si @ G[k] @ Si + Si @ RAL @ Si)
            lam = EM[k] @ Si

        # -- the gradient ---------------------------------------------------------------------------
        grad = np.zeros(p)
        LnA = Lam_next @ A  # [K1, nx, nx]
        grad[iA.reshape(-1)] = (np.einsum("kni,knj->ij", lam_next, F) + 2 * np.sum(LnA @ Pf, axis=0)).reshape(-1)
        grad[iB.reshape(-1)] = np.einsum("kni,nkj->ij", lam_next[:K], U).reshape(-1)
        grad[ic] = lam_next.sum(axis=(0, 1))
        grad[self.iLQ] = (2 * Lam_next.sum(0) @ LQ)[self.tril]
        grad[lay.m1] = lam.sum(0)
        grad[self.iLP] = (2 * Lam @ LP)[self.tril]

        # -- the Hessian: every stage's second derivative along the sensitivities, summed -----------
        fA = iA.reshape(-1)
        flat = lambda Z: np.swapaxes(Z, 0, 1).reshape(p, -1)  # noqa: E731  [K1, p, ...] -> [p, K1·…]
        ST = Sig[:, None] @ T  # [K1, N, nx, p]
        H = -np.tensordot(T, ST, axes=([0, 1, 2], [0, 1, 2]))  # −dmᵀ Σ dm
        D = -(Sig[:, None] @ dP @ Sig[:, None])  # [K1, p, nx, nx]
        V = (np.swapaxes(EM, 1, 2) @ T.reshape(K1, N, nx * p)).reshape(K1, nx * nx, p)
        W = flat(D.reshape(K1, p, nx * nx)) @ V.reshape(K1 * nx * nx, p)  # (e + μ)ᵀ dΣ dm
        H += W + W.T
        C = np.swapaxes(lam_next, 1, 2) @ E  # Σ_n λ eᵀ [K1, nx, nx]
        W = np.zeros((p, p))
        W[fA] = (np.sum(C[:, None] @ np.swapaxes(D, -1, -2), axis=0) * r).transpose(1, 2, 0).reshape(nx * nx, p)
        W[fA] -= (r[None, :, None] * (lam_next.transpose(2, 0, 1).reshape(nx, K1 * N)
                                      @ ST.reshape(K1 * N, nx * p)).reshape(nx, nx, p)).reshape(nx * nx, p)
        H -= W + W.T  # λᵀ dA (R dΣ e − R Σ dm)
        Xs = Sig[:, None] @ dP  # Σ dP
        XsT = np.swapaxes(Xs, -1, -2)
        H += 0.5 * N * flat(Xs.reshape(K1, p, -1)) @ flat(XsT.reshape(K1, p, -1)).T  # −½N log det
        Gt = G - R @ np.swapaxes(A, 0, 1) @ Lam_next @ A @ R  # ⟨G, Σ⟩ and ⟨Λ, A Pf Aᵀ⟩ through d²Σ
        Y = (Sig @ np.swapaxes(Gt, 1, 2) @ Sig)[:, None] @ dP
        W = flat(Y.reshape(K1, p, -1)) @ flat(XsT.reshape(K1, p, -1)).T
        H += W + W.T
        W = np.zeros((p, p))
        W[fA] = -2 * np.sum(LnA[:, None] @ (R @ D @ R), axis=0).transpose(1, 2, 0).reshape(nx * nx, p)
        H += W + W.T  # dA dPf Aᵀ
        H[np.ix_(fA, fA)] += 2 * np.einsum("kac,kbd->abcd", Lam_next, Pf).reshape(nx * nx, nx * nx)  # dA Pf dAᵀ
        H[np.ix_(self.iLQ, self.iLQ)] += self._factor_block(Lam_next.sum(0))  # dQ
        H[np.ix_(self.iLP, self.iLP)] += self._factor_block(Lam)  # dP1
        return float(loglik), grad, 0.5 * (H + H.T)


class IdentificationHessLag(ca.Callback):
    """IPOPT's ``hess_lag`` of :func:`~.identification._solver`'s objective ``−(L + log prior) / (N (K+1))``.

    The parameters ``p`` are those of the solver (``vec X̃, vec U, a, b``); the output is the upper
    triangle, as casadi's own ``nlp_hess_l``.
    """

    def __init__(self, nx: int, nu: int, K: int, N: int, measurement_variance):
        ca.Callback.__init__(self)
        self.nx, self.nu, self.K, self.N = nx, nu, K, N
        self.hessian = IdentificationHessian(nx, nu, measurement_variance)
        self.n = self.hessian.p
        self.n_p = nx * (K + 1) * N + nu * K * N + 2
        th, a, b = ca.SX.sym("theta", self.n), ca.SX.sym("a"), ca.SX.sym("b")
        H_prior, _ = ca.hessian(process_noise_log_prior_function(nx, nu)(th, a, b), th)
        self.prior_hessian = ca.Function("process_noise_prior_hessian", [th, a, b], [ca.densify(H_prior)])
        # casadi stores the upper triangle column by column: (row, column) with row ≤ column, by column
        rows, cols = np.triu_indices(self.n)
        order = np.lexsort((rows, cols))
        self.upper = (rows[order], cols[order])
        self.construct("identification_hess_lag", {})

    def get_n_in(self):
        return 4

    def get_n_out(self):
        return 1

    def get_name_in(self, i):
        return ("x", "p", "lam_f", "lam_g")[i]

    def get_name_out(self, i):
        return "triu_hess_gamma_x_x"

    def get_sparsity_in(self, i):
        return (ca.Sparsity.dense(self.n, 1), ca.Sparsity.dense(self.n_p, 1), ca.Sparsity.dense(1, 1),
                ca.Sparsity(0, 1))[i]

    def get_sparsity_out(self, i):
        return ca.Sparsity.upper(self.n)

    def eval(self, args):
        nx, nu, K, N = self.nx, self.nu, self.K, self.N
        theta = np.asarray(args[0], dtype=float).reshape(-1)
        p = np.asarray(args[1], dtype=float).reshape(-1)
        n_x = nx * (K + 1) * N
        # columns k·N + n, time-major (pack_identification_data)
        obs = p[:n_x].reshape(nx, (K + 1) * N, order="F").reshape(nx, K + 1, N).transpose(2, 1, 0)
        act = p[n_x:n_x + nu * K * N].reshape(nu, K * N, order="F").reshape(nu, K, N).transpose(2, 1, 0)
        _, _, H = self.hessian(theta, obs, act)
        H = H + np.asarray(self.prior_hessian(theta, p[-2], p[-1]))
        H *= -float(args[2]) / (N * (K + 1))
        return [ca.DM(ca.Sparsity.upper(self.n), H[self.upper])]
