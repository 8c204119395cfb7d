"""SX building blocks of the symbolic graphs: one closed-loop, filter, smoother and ``q_k`` step.

Each kernel is a plain function on casadi SX blocks; :mod:`.graphs` wraps them in SX
Functions and chains those over the horizon (:func:`scan_filter`), so derivatives of a step are
generated once and shared by all steps.
"""

from __future__ import annotations

import casadi as ca

from ..controllers import theta_step_sx
from ..numerics import LOG_2PI, symmetrise
from .packing import model_layout, moments_layout
from ..errors import UsageError

CONSTRUCTIONS = ("mx", "sx")
"""``"mx"``: SX steps chained by an MX ``mapaccum``; ``"sx"``: the same steps inlined into one SX graph."""


def check_construction(construction: str) -> str:
    """Return ``construction`` if it is one of :data:`CONSTRUCTIONS`; raise ``ValueError`` otherwise."""
    if construction not in CONSTRUCTIONS:
        raise UsageError(f"construction must be one of {CONSTRUCTIONS}, got {construction!r}")
    return construction


class LDL:
    """Pivot-free ``LDLᵀ`` factorisation of a small symmetric positive-definite SX matrix.

    Square-root free (no Cholesky), so the graph has no ``sqrt`` to differentiate, and stable
    for the SPD innovation and noise covariances it is used on (SPEC §4: "numerically safe").
    """

    def __init__(self, A):
        n = A.shape[0]
        L = [[None] * n for _ in range(n)]
        D = [None] * n
        for j in range(n):
            dj = A[j, j]
            for k in range(j):
                dj = dj - L[j][k] ** 2 * D[k]
            D[j] = dj
            for i in range(j + 1, n):
                v = A[i, j]
                for k in range(j):
                    v = v - L[i][k] * L[j][k] * D[k]
                L[i][j] = v / dj
        self.L, self.D, self.n = L, D, n

    def logdet(self):
        return sum(ca.log(d) for d in self.D)

    def solve(self, B):
        n, L, D = self.n, self.L, self.D
        z = []
        for i in range(n):
            r = B[i, :]
            for k in range(i):
                r = r - L[i][k] * z[k]
            z.append(r)
        z = [z[i] / D[i] for i in range(n)]
        x = [None] * n
        for i in reversed(range(n)):
            r = z[i]
            for k in range(i + 1, n):
                r = r - L[k][i] * x[k]
            x[i] = r
        return ca.vertcat(*x)


def closed_loop_sx(theta_k, model_k, nx: int, nu: int, ny: int):
    """Return ``Γ_k = Ā + B^P [F, e]`` [nx+ny, nx+1] and ``Π_k = Σ^P + B^P (Σ + F diag(ϖ) Fᵀ) B^Pᵀ`` (SPEC §3, §5)."""
    ml = model_layout(nx, nu, ny)
    Ad = ca.reshape(model_k[ml.Ad], nx, nx)
    Bd = ca.reshape(model_k[ml.Bd], nx, nu)
    Ay = ca.reshape(model_k[ml.Ay], ny, nx)
    By = ca.reshape(model_k[ml.By], ny, nu)
    cd, cy = model_k[ml.cd], model_k[ml.cy]
    SigmaP = symmetrise(ca.reshape(model_k[ml.Sigma_P], nx + ny, nx + ny))
    F, e, U = theta_step_sx(theta_k, nx, nu)
    # a controller acting on measured states adds the action noise F diag(ϖ) Fᵀ
    Sigma = U.T @ U + F @ ca.diag(model_k[ml.measurement_variance]) @ F.T
    BP = ca.vertcat(Bd, By)
    Abar = ca.vertcat(ca.horzcat(Ad, cd), ca.horzcat(Ay, cy))
    Gamma = Abar + BP @ ca.horzcat(F, e)
    Pi = symmetrise(SigmaP + BP @ Sigma @ BP.T)
    return Gamma, Pi


def kf_step_sx(m, P, y, A, b, C, d, Q, R, S):
    """One filter step of SPEC §4 on SX blocks; ``m`` [nx, N], ``y``, ``b``, ``d`` with N columns.

    Returns ``(m_{k|k}, P_{k|k}, m_{k+1|k}, P_{k+1|k}, Â_k, Q̂_k, loglik_k)`` with ``Q̂_k = Q - S R⁻¹ Sᵀ``.
    """
    N = m.shape[1]
    ny = y.shape[0]
    P = symmetrise(P)
    eps = y - C @ m - d
    CP = C @ P
    s = symmetrise(CP @ C.T + R)
    ls = LDL(s)
    G = ls.solve(CP).T
    mf = m + G @ eps
    # Joseph form, as the NumPy twin: a sum of PSD terms, so P_{k|k} stays PSD under rounding
    # where P - G C P can lose it (SPEC §4, "numerically safe form").
    IGC = ca.DM.eye(P.shape[0]) - G @ C
    Pf = symmetrise(IGC @ P @ IGC.T + G @ R @ G.T)
    ll = -0.5 * (N * (ny * LOG_2PI + ls.logdet()) + ca.sum1(ca.sum2(eps * ls.solve(eps))))
    # Decorrelated prediction: w = S R⁻¹ v + w', Cov(w') = Q - S R⁻¹ Sᵀ (SPEC §3-§4).
    KS = LDL(R).solve(S.T).T
    Ah = A - KS @ C
    Qh = symmetrise(Q - KS @ S.T)
    mp = Ah @ mf + b + KS @ (y - d)
    Pp = symmetrise(Ah @ Pf @ Ah.T + Qh)
    return mf, Pf, mp, Pp, Ah, Qh, ll


def rts_step_sx(ms_next, Ps_next, mf, Pf, mp_next, Pp_next, Ah, Qh):
    """One RTS step of SPEC §4: returns ``(m_{k|K}, P_{k|K}, Cov(x_{k+1}, x_k | Y))``."""
    J = LDL(symmetrise(Pp_next)).solve(Ah @ Pf).T  # J_k = P_{k|k} Âᵀ P_{k+1|k}⁻¹
    ms = mf + J @ (ms_next - mp_next)
    # P_{k|k} + J (P_{k+1|K} - P_{k+1|k}) Jᵀ as a sum of PSD terms, as the NumPy twin (SPEC §4).
    IJA = ca.DM.eye(Pf.shape[0]) - J @ Ah
    Ps = symmetrise(IJA @ Pf @ IJA.T + J @ Qh @ J.T + J @ Ps_next @ J.T)
    return ms, Ps, Ps_next @ J.T


def q_step_sx(theta_k, model_k, moments_k, nx: int, nu: int, ny: int):
    """Return one step's term of ``𝓛(θ, θ^i)`` (SPEC §5), constant ``-½ N (nx+ny) log 2π`` included."""
    n, nz = nx + ny, nx + 1
    mlay = moments_layout(nx, ny)
    Phi = ca.reshape(moments_k[mlay.Phi], n, n)
    Psi = ca.reshape(moments_k[mlay.Psi], n, nz)
    Sz = ca.reshape(moments_k[mlay.S], nz, nz)
    N = moments_k[mlay.N]
    Gamma, Pi = closed_loop_sx(theta_k, model_k, nx, nu, ny)
    W = symmetrise(Phi - Psi @ Gamma.T - Gamma @ Psi.T + Gamma @ Sz @ Gamma.T)
    lp = LDL(Pi)
    return -0.5 * (N * (n * LOG_2PI + lp.logdet()) + ca.trace(lp.solve(W)))


def scan_filter(step: ca.Function, construction: str, K: int, M1, P1, *per_step):
    """Return the log-likelihood of ``step`` chained over K steps from ``(M1, P1)``.

    ``step(m, P, ll, *inputs_k) -> (m', P', ll', ...)``; each of ``per_step`` holds K equal
    column blocks, block k being step k's input (a parameter column, or N data columns).
    ``"mx"``: an MX ``mapaccum`` (one derivative of the step, shared); ``"sx"``: unrolled.
    """
    if construction == "mx":
        return step.mapaccum(f"{step.name()}_scan", K, 3, {})(M1, P1, 0, *per_step)[2][-1]
    m, P, L = M1, P1, ca.SX(0)
    widths = [X.shape[1] // K for X in per_step]
    for k in range(K):
        m, P, L = step(m, P, L, *[X[:, k * w:(k + 1) * w] for X, w in zip(per_step, widths)])[:3]
    return L
