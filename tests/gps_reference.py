"""The per-step η search of the GPS code base, rewritten in NumPy as an independent reference (not a test module).

It follows ``traj_opt_lqr_python.py`` with ``cons_per_step = True`` (cbfinn/gps, the PILQR branch)
step by step: every round runs the backward pass, retrying a non-PD step ``t`` at ``η_t + δ_t``
(``δ_t`` doubling from 1e-4; GPS's ``eta0`` is the same array as ``eta``, so the increments add
up), measures the per-step KL under the new controller's marginals, stops when every step is
within 10 % of its bound, and otherwise moves **every** step's ``η_t`` inside its bracket
(``[1e-8, 1e16]`` at the start of the call, never reopened). After 20 rounds it takes up to 200
Adam steps on ``η_{0..K-2}`` (the last step is left out, as in GPS) with the gradient
``KL_t − ε_t``, rate 0.005. ``freeze_converged`` leaves a step within its tolerance where it is,
the rule of :func:`emgps_casadi.trajopt.kl_lqr.kl_lqr_per_step`.

It shares nothing with the package but the controller container and the KL formula's inputs:
the backward pass and the marginals are written out again here.
"""

from typing import NamedTuple

import numpy as np


class GPSSearch(NamedTuple):
    F: np.ndarray
    e: np.ndarray
    cov: np.ndarray
    eta: np.ndarray
    kl: np.ndarray
    converged: bool
    rounds: int
    """Backward passes of the search (bracketing rounds, then Adam steps)."""


def _backward(A, B, c, C, cv, prev_F, prev_e, prev_prec, eta):
    K, nx, nu = A.shape[0], A.shape[1], B.shape[2]
    Vxx, Vx = np.zeros((nx, nx)), np.zeros(nx)
    F, e, S = np.zeros((K, nu, nx)), np.zeros((K, nu)), np.zeros((K, nu, nu))
    for t in range(K - 1, -1, -1):
        Fm = np.hstack([A[t], B[t]])
        Qtt = C[t] + Fm.T @ Vxx @ Fm
        Qt = cv[t] + Fm.T @ (Vx + Vxx @ c[t])
        Qtt = 0.5 * (Qtt + Qtt.T)
        inv_term = Qtt[nx:, nx:] / eta[t] + prev_prec[t]
        k_term = Qt[nx:] / eta[t] - prev_prec[t] @ prev_e[t]
        K_term = Qtt[nx:, :nx] / eta[t] - prev_prec[t] @ prev_F[t]
        try:
            L = np.linalg.cholesky(inv_term)
        except np.linalg.LinAlgError:
            return None, t
        S[t] = np.linalg.inv(L @ L.T)
        e[t] = -S[t] @ k_term
        F[t] = -S[t] @ K_term
        Vxx = Qtt[:nx, :nx] + F[t].T @ Qtt[nx:, nx:] @ F[t] + 2 * Qtt[:nx, nx:] @ F[t]
        Vxx = 0.5 * (Vxx + Vxx.T)
        Vx = Qt[:nx] + Qt[nx:] @ F[t] + e[t] @ Qtt[nx:, nx:] @ F[t] + Qtt[:nx, nx:] @ e[t]
    return (F, e, 0.5 * (S + S.transpose(0, 2, 1))), None


def _kl(A, B, c, W, F, e, S, prev_F, prev_e, prev_S, m1, P1):
    K, nu = F.shape[0], F.shape[1]
    mu, sigma = np.asarray(m1, float), np.asarray(P1, float)
    out = np.zeros(K)
    for t in range(K):
        prec = np.linalg.inv(prev_S[t])
        dK, dk = prev_F[t] - F[t], prev_e[t] - e[t]
        out[t] = max(0.0, 0.5 * (np.linalg.slogdet(prev_S[t])[1] - np.linalg.slogdet(S[t])[1] - nu
                                 + np.trace(prec @ S[t]) + dk @ prec @ dk + mu @ dK.T @ prec @ dK @ mu
                                 + np.trace(dK.T @ prec @ dK @ sigma) + 2 * dk @ prec @ dK @ mu))
        Acl = A[t] + B[t] @ F[t]
        mu = Acl @ mu + B[t] @ e[t] + c[t]
        sigma = Acl @ sigma @ Acl.T + B[t] @ S[t] @ B[t].T + W[t]
    return out


def gps_per_step_search(A, B, c, W, C, cv, m1, P1, prev, epsilon, eta0=1.0, tol=0.1, bracket_rounds=20,
                        adam_steps=200, freeze_converged=False):
    """Return the :class:`GPSSearch` of GPS's per-step dual search (see the module docstring)."""
    K = A.shape[0]
    eps = np.broadcast_to(np.asarray(epsilon, float), (K,))
    prev_prec = np.linalg.inv(prev.cov)
    eta = np.broadcast_to(np.asarray(eta0, float), (K,)).copy()
    min_eta, max_eta = np.full(K, 1e-8), np.full(K, 1e16)

    def solve(eta):
        delta = np.full(K, 1e-4)
        while True:
            res, fail = _backward(A, B, c, C, cv, prev.F, prev.e, prev_prec, eta)
            if res is not None:
                return res
            eta[fail] = eta[fail] + delta[fail]
            delta[fail] *= 2
            if eta[fail] >= 1e16:
                raise ValueError("no PD solution")

    def converged(con):
        return np.all(np.abs(con) < tol * eps)

    for rnd in range(bracket_rounds):
        F, e, S = solve(eta)
        kl = _kl(A, B, c, W, F, e, S, prev.F, prev.e, prev.cov, m1, P1)
        con = kl - eps
        if converged(con):
            return GPSSearch(F, e, S, eta, kl, True, rnd + 1)
        for t in range(K):
            if freeze_converged and abs(con[t]) < tol * eps[t]:
                continue
            if con[t] < 0:
                max_eta[t] = eta[t]
                eta[t] = max(np.sqrt(min_eta[t] * max_eta[t]), 0.1 * max_eta[t])
            else:
                min_eta[t] = eta[t]
                eta[t] = min(np.sqrt(min_eta[t] * max_eta[t]), 10.0 * min_eta[t])
    m_b, v_b = np.zeros(K - 1), np.zeros(K - 1)
    for itr in range(adam_steps):
        F, e, S = solve(eta)
        kl = _kl(A, B, c, W, F, e, S, prev.F, prev.e, prev.cov, m1, P1)
        con = kl - eps
        if converged(con):
            return GPSSearch(F, e, S, eta, kl, True, bracket_rounds + itr + 1)
        g = con[:-1].copy()
        if freeze_converged:
            g[np.abs(con[:-1]) < tol * eps[:-1]] = 0.0
        m_b = 0.9 * m_b + 0.1 * g
        v_b = 0.999 * v_b + 0.001 * g**2
        m_u, v_u = m_b / (1 - 0.9 ** (itr + 1)), v_b / (1 - 0.999 ** (itr + 1))
        eta[:-1] = np.clip(eta[:-1] + 0.005 * m_u / (np.sqrt(v_u) + 1e-8), 1e-8, 1e16)
    return GPSSearch(F, e, S, eta, kl, False, bracket_rounds + adam_steps)
