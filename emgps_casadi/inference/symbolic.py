"""Symbolic CasADi graphs of the closed-loop filter, smoother and EM auxiliary function.

The graphs are parametric in the controller parameters ``θ`` (SPEC §3 layout, see
:func:`emgps_casadi.controllers.theta_step_layout`), the fitted model and the data, so one
graph serves every EM iteration of a problem shape. :func:`symbolic_inference` returns a cached
:class:`SymbolicInference` per shape; its casadi Functions are built on first use (optionally
saved to and loaded from a directory with ``casadi.Function.save/load``).

Construction (``construction=``):

- ``"mx"`` (default): every step is an SX Function (inverses done inside SX, ecosystem notes §2),
  chained by an MX ``mapaccum``; derivatives of the step are generated once and shared by all
  steps, so the covariance-block Hessian builds in about a second.
- ``"sx"``: the same SX step Functions inlined into one unrolled SX graph; faster to evaluate,
  slower to differentiate twice.

Argument conventions of the Functions (casadi matrices are column-major, and sequences are
laid out time-major: column ``k·N + n`` holds step ``k`` of sequence ``n``):

============  =====================  ===============================================
name          shape                  content
============  =====================  ===============================================
``theta``     [K·p, 1]               ``col(θ_1..θ_K)``, ``θ_k = (vec F_k, e_k, vech U_k)``
``model``     [n_model, K]           :func:`pack_model` (column k: step k's model)
``Y``         [ny, K·N]              :func:`pack_data`
``m1``        [nx, 1]                mean of ``x_1`` (shared by the sequences)
``P1``        [nx, nx]               covariance of ``x_1``
``moments``   [n_moments, K]         :func:`pack_moments` (column k: ``vec Φ_k, vec Ψ_k, vec S_k, N``)
============  =====================  ===============================================
"""

from __future__ import annotations

import hashlib
import logging
import math
import os
import time
from functools import cached_property, lru_cache
from pathlib import Path
from typing import NamedTuple

import casadi as ca
import numpy as np

from ..controllers import theta_step_layout
from .kalman import Moments
from .lgssm import LGSSM, TVLGModel

log = logging.getLogger(__name__)

_LOG_2PI = math.log(2.0 * math.pi)
CONSTRUCTIONS = ("mx", "sx")


# ---------------------------------------------------------------------------------------------
# Packing of numeric arrays into the Functions' parameter columns
# ---------------------------------------------------------------------------------------------
class ModelLayout(NamedTuple):
    """Rows of one step's model column (all matrices vectorised column-major)."""

    nx: int
    nu: int
    ny: int
    Ad: slice
    Bd: slice
    Ay: slice
    By: slice
    cd: slice
    cy: slice
    Sigma_P: slice
    measurement_noise: slice
    size: int


def model_layout(nx: int, nu: int, ny: int) -> ModelLayout:
    """Return the row slices of ``vec Ad, vec Bd, vec Ay, vec By, cd, cy, vec Σ^P, ϖ`` in a model column."""
    sizes = [nx * nx, nx * nu, ny * nx, ny * nu, nx, ny, (nx + ny) ** 2, nx]
    edges = np.concatenate([[0], np.cumsum(sizes)]).tolist()
    sl = [slice(a, b) for a, b in zip(edges[:-1], edges[1:])]
    return ModelLayout(nx, nu, ny, *sl, size=edges[-1])


class MomentsLayout(NamedTuple):
    """Rows of one step's moments column (vectorised column-major)."""

    nx: int
    ny: int
    Phi: slice
    Psi: slice
    S: slice
    N: int
    size: int


def moments_layout(nx: int, ny: int) -> MomentsLayout:
    """Return the row slices of ``vec Φ_k, vec Ψ_k, vec S_k`` and the row of ``N`` in a moments column."""
    n, nz = nx + ny, nx + 1
    a, b, c = n * n, n * nz, nz * nz
    return MomentsLayout(nx, ny, slice(0, a), slice(a, a + b), slice(a + b, a + b + c), a + b + c, a + b + c + 1)


class LGSSMLayout(NamedTuple):
    """Rows of one step's column of a packed :class:`LGSSM` (column-major vectors)."""

    nx: int
    ny: int
    nu: int
    A: slice
    B: slice
    b: slice
    C: slice
    D: slice
    d: slice
    Q: slice
    R: slice
    S: slice
    size: int


def lgssm_layout(nx: int, ny: int, nu: int = 0) -> LGSSMLayout:
    """Return the row slices of ``vec A, vec B, b, vec C, vec D, d, vec Q, vec R, vec S`` in an LGSSM column."""
    sizes = [nx * nx, nx * nu, nx, ny * nx, ny * nu, ny, nx * nx, ny * ny, nx * ny]
    edges = np.concatenate([[0], np.cumsum(sizes)]).tolist()
    sl = [slice(a, b) for a, b in zip(edges[:-1], edges[1:])]
    return LGSSMLayout(nx, ny, nu, *sl, size=edges[-1])


def _vec(a: np.ndarray) -> np.ndarray:
    """Return ``vec`` of each matrix of a [K, r, c] stack, column-major, shape [K, r·c]."""
    return np.swapaxes(a, 1, 2).reshape(a.shape[0], -1)


def pack_model(model: TVLGModel) -> np.ndarray:
    """Return the model's per-step parameter columns, shape [n_model, K] (see :func:`model_layout`)."""
    cols = [_vec(model.Ad), _vec(model.Bd), _vec(model.Ay), _vec(model.By), model.cd, model.cy, _vec(model.Sigma_P),
            np.broadcast_to(model.measurement_noise, (model.K, model.nx))]
    return np.ascontiguousarray(np.concatenate(cols, axis=1).T)


def pack_moments(moments: Moments) -> np.ndarray:
    """Return the moments' per-step columns ``(vec Φ_k, vec Ψ_k, vec S_k, N)``, shape [n_moments, K]."""
    K = moments.Phi.shape[0]
    if moments.Psi.shape[2] != moments.S.shape[1]:
        raise ValueError(f"moments.Psi {moments.Psi.shape} and moments.S {moments.S.shape} do not match")
    cols = [_vec(moments.Phi), _vec(moments.Psi), _vec(moments.S), np.full((K, 1), float(moments.N))]
    return np.ascontiguousarray(np.concatenate(cols, axis=1).T)


def pack_lgssm(lgssm: LGSSM) -> np.ndarray:
    """Return an LGSSM's per-step columns, shape [n_lgssm, K] (see :func:`lgssm_layout`)."""
    K, nx, ny, nu = lgssm.K, lgssm.nx, lgssm.ny, lgssm.nu
    B = lgssm.B if lgssm.has_inputs else np.zeros((K, nx, 0))
    D = lgssm.D if lgssm.has_inputs else np.zeros((K, ny, 0))
    cols = [_vec(lgssm.A), _vec(B), lgssm.b, _vec(lgssm.C), _vec(D), lgssm.d]
    cols += [_vec(lgssm.Q), _vec(lgssm.R), _vec(lgssm.S)]
    assert nu == B.shape[2]
    return np.ascontiguousarray(np.concatenate(cols, axis=1).T)


def pack_data(y) -> np.ndarray:
    """Return measurements ``y`` [K, ny] or [N, K, ny] as the [ny, K·N] matrix the Functions take."""
    y = np.asarray(y, dtype=float)
    Y = y[None] if y.ndim == 2 else y
    if Y.ndim != 3:
        raise ValueError(f"y must have shape (K, ny) or (N, K, ny), got {y.shape}")
    N, K, ny = Y.shape
    return np.ascontiguousarray(Y.transpose(2, 1, 0).reshape(ny, K * N))


def unpack_states(X: np.ndarray, N: int) -> np.ndarray:
    """Return a [nx, T·N] time-major matrix as an array [N, T, nx] (or [T, nx] if ``N == 1``)."""
    X = np.asarray(X)
    nx, TN = X.shape
    out = X.reshape(nx, TN // N, N).transpose(2, 1, 0)
    return out[0] if N == 1 else out


def unpack_covs(P: np.ndarray) -> np.ndarray:
    """Return a [nx, nx·T] horizontal stack of matrices as an array [T, nx, nx]."""
    P = np.asarray(P)
    nx = P.shape[0]
    return P.reshape(nx, -1, nx).transpose(1, 0, 2)


# ---------------------------------------------------------------------------------------------
# SX building blocks
# ---------------------------------------------------------------------------------------------
def _sym(M):
    return 0.5 * (M + M.T)


class _LDL:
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


def _controller_sx(theta_k, nx: int, nu: int):
    """Return ``(F, e, Σ = UᵀU)`` from one step's ``θ_k`` (SPEC §3 layout)."""
    lay = theta_step_layout(nx, nu)
    F = ca.reshape(theta_k[lay.F], nu, nx)
    e = theta_k[lay.e]
    U = ca.SX.zeros(nu, nu)
    for i, (r, c) in enumerate(zip(lay.triu_rows, lay.triu_cols)):
        U[int(r), int(c)] = theta_k[lay.chol.start + i]
    return F, e, U.T @ U


def _closed_loop_sx(theta_k, model_k, nx: int, nu: int, ny: int):
    """Return ``Γ_k = Ā + B^P [F, e]`` [nx+ny, nx+1] and ``Π_k = Σ^P + B^P (Σ + F diag(ϖ) Fᵀ) B^Pᵀ`` (SPEC §3, §5)."""
    ml = model_layout(nx, nu, ny)
    Ad = ca.reshape(model_k[ml.Ad], nx, nx)
    Bd = ca.reshape(model_k[ml.Bd], nx, nu)
    Ay = ca.reshape(model_k[ml.Ay], ny, nx)
    By = ca.reshape(model_k[ml.By], ny, nu)
    cd, cy = model_k[ml.cd], model_k[ml.cy]
    SigmaP = _sym(ca.reshape(model_k[ml.Sigma_P], nx + ny, nx + ny))
    F, e, Sigma = _controller_sx(theta_k, nx, nu)
    # a controller acting on measured states adds the action noise F diag(ϖ) Fᵀ
    Sigma = Sigma + F @ ca.diag(model_k[ml.measurement_noise]) @ F.T
    BP = ca.vertcat(Bd, By)
    Abar = ca.vertcat(ca.horzcat(Ad, cd), ca.horzcat(Ay, cy))
    Gamma = Abar + BP @ ca.horzcat(F, e)
    Pi = _sym(SigmaP + BP @ Sigma @ BP.T)
    return Gamma, Pi


def _kf_step_sx(m, P, y, A, b, C, d, Q, R, S):
    """One filter step of SPEC §4 on SX blocks; ``m`` [nx, N], ``y``, ``b``, ``d`` with N columns.

    Returns ``(m_{k|k}, P_{k|k}, m_{k+1|k}, P_{k+1|k}, Â_k, loglik_k)``.
    """
    N = m.shape[1]
    ny = y.shape[0]
    P = _sym(P)
    eps = y - C @ m - d
    CP = C @ P
    s = _sym(CP @ C.T + R)
    ls = _LDL(s)
    G = ls.solve(CP).T
    mf = m + G @ eps
    Pf = _sym(P - G @ CP)
    ll = -0.5 * (N * (ny * _LOG_2PI + ls.logdet()) + ca.sum1(ca.sum2(eps * ls.solve(eps))))
    # Decorrelated prediction: w = S R⁻¹ v + w', Cov(w') = Q - S R⁻¹ Sᵀ (SPEC §3-§4).
    KS = _LDL(R).solve(S.T).T
    Ah = A - KS @ C
    mp = Ah @ mf + b + KS @ (y - d)
    Pp = _sym(Ah @ Pf @ Ah.T + Q - KS @ S.T)
    return mf, Pf, mp, Pp, Ah, ll


def _rts_step_sx(ms_next, Ps_next, mf, Pf, mp_next, Pp_next, Ah):
    """One RTS step of SPEC §4: returns ``(m_{k|K}, P_{k|K}, Cov(x_{k+1}, x_k | Y))``."""
    J = _LDL(_sym(Pp_next)).solve(Ah @ Pf).T  # J_k = P_{k|k} Âᵀ P_{k+1|k}⁻¹
    ms = mf + J @ (ms_next - mp_next)
    Ps = _sym(Pf + J @ (Ps_next - Pp_next) @ J.T)
    return ms, Ps, Ps_next @ J.T


def _q_step_sx(theta_k, model_k, moments_k, nx: int, nu: int, ny: int):
    """Return one step's term of ``𝓛(θ, θ^i)`` (SPEC §5), constant ``-½ N (nx+ny) log 2π`` included."""
    n, nz = nx + ny, nx + 1
    mlay = moments_layout(nx, ny)
    Phi = ca.reshape(moments_k[mlay.Phi], n, n)
    Psi = ca.reshape(moments_k[mlay.Psi], n, nz)
    Sz = ca.reshape(moments_k[mlay.S], nz, nz)
    N = moments_k[mlay.N]
    Gamma, Pi = _closed_loop_sx(theta_k, model_k, nx, nu, ny)
    W = _sym(Phi - Psi @ Gamma.T - Gamma @ Psi.T + Gamma @ Sz @ Gamma.T)
    lp = _LDL(Pi)
    return -0.5 * (N * (n * _LOG_2PI + lp.logdet()) + ca.trace(lp.solve(W)))


def _reverse_blocks(X, width: int):
    return ca.horzcat(*reversed(ca.horzsplit(X, width)))


def _code_fingerprint() -> str:
    """Return a short hash of the graph-defining code and casadi's version, naming cache files."""
    from .. import controllers

    h = hashlib.sha1(Path(__file__).read_bytes())
    h.update(Path(controllers.__file__).read_bytes())  # the θ layout
    h.update(ca.__version__.encode())
    return h.hexdigest()[:10]


# ---------------------------------------------------------------------------------------------
# The per-shape graph collection
# ---------------------------------------------------------------------------------------------
class SymbolicInference:
    """CasADi Functions of the closed-loop likelihood and the EM auxiliary function, one shape.

    Obtain instances through :func:`symbolic_inference`, which caches them per shape. Every
    Function is built on first access (or loaded from ``cache_dir``) and then reused; the
    seconds each took are in :attr:`build_times`.

    Parameters
    ----------
    K, nx, nu, ny : int
        Horizon and dimensions of state, action and cost channel.
    N : int
        Number of measurement sequences in ``Y`` (their log-likelihoods are summed).
    construction : {"mx", "sx"}
        MX ``mapaccum`` over SX steps, or one unrolled SX graph (see the module docstring).
    cache_dir : path, optional
        Directory for serialized Functions; files are keyed by shape, construction, casadi
        version and a hash of the code, so stale files are never loaded. Measured at K = 30
        (``benchmarks/bench_inference.py``), serialized derivative graphs are large (the
        covariance-block Hessian is about 60 MB for ``"mx"``, 380 MB for ``"sx"``) and load
        *slower* than they build in memory, so leave the cache off unless a build is much costlier
        than its size suggests.

    Attributes
    ----------
    theta_layout : ThetaLayout
        Layout of one step's ``θ_k`` (size ``p``).
    n_theta : int
        ``K · p``.
    sigma_index : array [K · nu(nu+1)/2]
        Positions of the covariance parameters ``vech U_k`` (all k) in ``θ``.
    """

    def __init__(self, K: int, nx: int, nu: int, ny: int, N: int = 1, construction: str = "mx", cache_dir=None):
        if construction not in CONSTRUCTIONS:
            raise ValueError(f"construction must be one of {CONSTRUCTIONS}, got {construction!r}")
        for name, v in (("K", K), ("nx", nx), ("nu", nu), ("ny", ny), ("N", N)):
            if int(v) != v or v < 1:
                raise ValueError(f"{name} must be a positive integer, got {v}")
        self.K, self.nx, self.nu, self.ny, self.N = int(K), int(nx), int(nu), int(ny), int(N)
        self.construction = construction
        self.cache_dir = None if cache_dir is None else Path(cache_dir)
        self.theta_layout = theta_step_layout(nx, nu)
        self.model_layout = model_layout(nx, nu, ny)
        self.moments_layout = moments_layout(nx, ny)
        p = self.theta_layout.size
        self.n_theta = self.K * p
        self.sigma_index = (np.arange(self.K)[:, None] * p + np.arange(p)[self.theta_layout.chol][None, :]).ravel()
        self.build_times: dict[str, float] = {}
        self._graphs: dict = {}

    def __repr__(self) -> str:
        return (
            f"SymbolicInference(K={self.K}, nx={self.nx}, nu={self.nu}, ny={self.ny}, N={self.N}, "
            f"construction={self.construction!r})"
        )

    # -- caching ----------------------------------------------------------------------------
    def _key(self) -> str:
        return f"K{self.K}_nx{self.nx}_nu{self.nu}_ny{self.ny}_N{self.N}_{self.construction}_{_code_fingerprint()}"

    def _function(self, name: str, build) -> ca.Function:
        t0 = time.perf_counter()
        path = None if self.cache_dir is None else self.cache_dir / f"emgps_{name}_{self._key()}.casadi"
        if path is not None and path.exists():
            f = ca.Function.load(str(path))
            source = "loaded"
        else:
            f = build()
            source = "built"
            if path is not None:
                path.parent.mkdir(parents=True, exist_ok=True)
                tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
                f.save(str(tmp))
                tmp.replace(path)
        self.build_times[name] = time.perf_counter() - t0
        log.debug("%s %s in %.3f s", source, name, self.build_times[name])
        return f

    # -- symbols ----------------------------------------------------------------------------
    def _symbols(self, SYM):
        K, nx, ny, N = self.K, self.nx, self.ny, self.N
        return dict(
            theta=SYM.sym("theta", self.n_theta),
            model=SYM.sym("model", self.model_layout.size, K),
            Y=SYM.sym("Y", ny, K * N),
            m1=SYM.sym("m1", nx),
            P1=SYM.sym("P1", nx, nx),
            moments=SYM.sym("moments", self.moments_layout.size, K),
        )

    @property
    def _SYM(self):
        return ca.MX if self.construction == "mx" else ca.SX

    # -- SX step Functions --------------------------------------------------------------------
    @cached_property
    def kf_step(self) -> ca.Function:
        """SX Function ``(m[nx,N], P, ll, θ_k, model_k, y_k[ny,N]) -> (m_{k+1|k}, P_{k+1|k}, ll + ll_k)``."""
        return self._kf_step(full=False)

    @cached_property
    def kf_step_full(self) -> ca.Function:
        """As :attr:`kf_step`, also returning ``m_{k|k}, P_{k|k}, Â_k`` for the smoother."""
        return self._kf_step(full=True)

    def _kf_step(self, full: bool) -> ca.Function:
        nx, nu, ny, N = self.nx, self.nu, self.ny, self.N
        m, P, ll = ca.SX.sym("m", nx, N), ca.SX.sym("P", nx, nx), ca.SX.sym("ll")
        th = ca.SX.sym("theta_k", self.theta_layout.size)
        mod = ca.SX.sym("model_k", self.model_layout.size)
        y = ca.SX.sym("y_k", ny, N)
        Gamma, Pi = _closed_loop_sx(th, mod, nx, nu, ny)
        A, b, C, d = Gamma[:nx, :nx], Gamma[:nx, nx], Gamma[nx:, :nx], Gamma[nx:, nx]
        Q, S, R = Pi[:nx, :nx], Pi[:nx, nx:], Pi[nx:, nx:]
        mf, Pf, mp, Pp, Ah, llk = _kf_step_sx(m, P, y, A, ca.repmat(b, 1, N), C, ca.repmat(d, 1, N), Q, R, S)
        ins, in_names = [m, P, ll, th, mod, y], ["m", "P", "ll", "theta_k", "model_k", "y_k"]
        outs, out_names = [mp, Pp, ll + llk], ["m_next", "P_next", "ll_next"]
        if full:
            outs, out_names = outs + [mf, Pf, Ah], out_names + ["m_filt", "P_filt", "A_hat"]
        return ca.Function("kf_step_full" if full else "kf_step", ins, outs, in_names, out_names, {"cse": True})

    @cached_property
    def rts_step(self) -> ca.Function:
        """SX Function of one RTS step (SPEC §4).

        ``(m_{k+1|K}, P_{k+1|K}, m_{k|k}, P_{k|k}, m_{k+1|k}, P_{k+1|k}, Â_k) -> (m_{k|K}, P_{k|K}, cross_k)``;
        means have N columns.
        """
        nx, N = self.nx, self.N
        ms, Ps = ca.SX.sym("m_smooth_next", nx, N), ca.SX.sym("P_smooth_next", nx, nx)
        mf, Pf = ca.SX.sym("m_filt", nx, N), ca.SX.sym("P_filt", nx, nx)
        mp, Pp = ca.SX.sym("m_pred_next", nx, N), ca.SX.sym("P_pred_next", nx, nx)
        Ah = ca.SX.sym("A_hat", nx, nx)
        out = _rts_step_sx(ms, Ps, mf, Pf, mp, Pp, Ah)
        return ca.Function(
            "rts_step", [ms, Ps, mf, Pf, mp, Pp, Ah], list(out),
            ["m_smooth_next", "P_smooth_next", "m_filt", "P_filt", "m_pred_next", "P_pred_next", "A_hat"],
            ["m_smooth", "P_smooth", "cross"], {"cse": True},
        )

    @cached_property
    def q_step(self) -> ca.Function:
        """Per-step SX kernel ``q_k(θ_k, model_k, moments_k) -> scalar`` of ``𝓛(θ, θ^i)`` (SPEC §5).

        ``q_k = -½ [N (nx+ny) log 2π + N log det Π_k + tr(Π_k⁻¹ W_k)]``; ``𝓛 = Σ_k q_k``. ``θ_k``
        is [p], ``model_k`` a column of :func:`pack_model`, ``moments_k`` one of
        :func:`pack_moments`. Map it over k (``q_step.map(K)``) inside an NLP for an exact,
        block-diagonal Hessian.
        """
        th = ca.SX.sym("theta_k", self.theta_layout.size)
        mod = ca.SX.sym("model_k", self.model_layout.size)
        mom = ca.SX.sym("moments_k", self.moments_layout.size)
        q = _q_step_sx(th, mod, mom, self.nx, self.nu, self.ny)
        return ca.Function("q_step", [th, mod, mom], [q], ["theta_k", "model_k", "moments_k"], ["q"], {"cse": True})

    # -- graphs -----------------------------------------------------------------------------
    def _loglik_graph(self):
        """Return the symbols and the expression of ``L_θ(Y)`` (SPEC §4), built once."""
        if "loglik" not in self._graphs:
            s = self._symbols(self._SYM)
            K, p, N = self.K, self.theta_layout.size, self.N
            Theta = ca.reshape(s["theta"], p, K)
            M1 = ca.repmat(s["m1"], 1, N)
            if self.construction == "mx":
                _, _, LL = self.kf_step.mapaccum("kf_scan", K, 3, {})(M1, s["P1"], 0, Theta, s["model"], s["Y"])
                L = LL[-1]
            else:
                m, P, L = M1, s["P1"], ca.SX(0)
                for k in range(K):
                    m, P, L = self.kf_step(m, P, L, Theta[:, k], s["model"][:, k], s["Y"][:, k * N:(k + 1) * N])
            self._graphs["loglik"] = (s, L)
        return self._graphs["loglik"]

    def _loglik_io(self, outs, out_names):
        s, _ = self._loglik_graph()
        names = ["theta", "model", "Y", "m1", "P1"]
        return [s[n] for n in names], outs, names, out_names

    @cached_property
    def loglik(self) -> ca.Function:
        """Function ``(theta, model, Y, m1, P1) -> L``: the marginal log-likelihood ``L_θ(Y)`` (SPEC §4).

        Summed over the N sequences of ``Y``.
        """

        def build():
            s, L = self._loglik_graph()
            return ca.Function("loglik", *self._loglik_io([L], ["L"]))

        return self._function("loglik", build)

    @cached_property
    def loglik_grad(self) -> ca.Function:
        """Function ``(theta, model, Y, m1, P1) -> (L, grad)``, ``grad`` [K·p] the exact gradient ``∇_θ L_θ(Y)``."""

        def build():
            s, L = self._loglik_graph()
            return ca.Function("loglik_grad", *self._loglik_io([L, ca.gradient(L, s["theta"])], ["L", "grad"]))

        return self._function("loglik_grad", build)

    @cached_property
    def loglik_hess_cov(self) -> ca.Function:
        """Function ``(theta, model, Y, m1, P1) -> H_cov``, the Hessian columns of the covariance parameters.

        ``H_cov = ∇²_θ L_θ(Y)[:, sigma_index]``, shape [K·p, K·nu(nu+1)/2] (forward-over-reverse
        in the ``vech U_k`` directions only, SPEC §7); its rows ``sigma_index`` are the principal
        covariance block.
        """

        def build():
            s, L = self._loglik_graph()
            g = ca.gradient(L, s["theta"])
            E = np.zeros((self.n_theta, self.sigma_index.size))
            E[self.sigma_index, np.arange(self.sigma_index.size)] = 1.0
            H = ca.jtimes(g, s["theta"], ca.DM(E))
            return ca.Function("loglik_hess_cov", *self._loglik_io([H], ["H_cov"]))

        return self._function("loglik_hess_cov", build)

    @cached_property
    def loglik_hess(self) -> ca.Function:
        """Function ``(theta, model, Y, m1, P1) -> (L, grad, H)`` with the full dense Hessian [K·p, K·p].

        ``"mx"``: forward-over-reverse in all K·p directions (about 1 s to build at K = 30, where
        ``casadi.hessian`` takes 16 s for the same evaluation time). ``"sx"``: ``casadi.hessian``
        of the unrolled graph, several times faster to evaluate but one to two minutes to build
        at K = 30. Prefer :attr:`loglik_hess_cov` when only the covariance columns are needed.
        """

        def build():
            s, L = self._loglik_graph()
            if self.construction == "mx":
                g = ca.gradient(L, s["theta"])
                H = ca.jtimes(g, s["theta"], ca.DM.eye(self.n_theta))
                H = 0.5 * (H + H.T)
            else:
                H, g = ca.hessian(L, s["theta"])
            return ca.Function("loglik_hess", *self._loglik_io([L, g, H], ["L", "grad", "H"]))

        return self._function("loglik_hess", build)

    @cached_property
    def smoother(self) -> ca.Function:
        """Function ``(theta, model, Y, m1, P1) -> (means, covs, cross_covs, L)``: the symbolic RTS smoother.

        ``means`` [nx, (K+1)·N] (column ``k·N + n``: ``E[x_k | Y]`` of sequence n), ``covs``
        [nx, nx·(K+1)], ``cross_covs`` [nx, nx·K] (``Cov(x_{k+1}, x_k | Y)``); see
        :meth:`unpack_smoother`. Unlike :func:`~.kalman.kalman_smoother`, which falls back to a
        pseudo-inverse, it needs positive-definite predicted covariances ``P_{k+1|k}``.
        """

        def build():
            s = self._symbols(self._SYM)
            K, p, N, nx = self.K, self.theta_layout.size, self.N, self.nx
            Theta = ca.reshape(s["theta"], p, K)
            M1 = ca.repmat(s["m1"], 1, N)
            if self.construction == "mx":
                fwd = self.kf_step_full.mapaccum("kf_scan_full", K, 3, {})
                Mp, Pp, LL, Mf, Pf, Ah = fwd(M1, s["P1"], 0, Theta, s["model"], s["Y"])
                L = LL[-1]
                mK, PK = Mp[:, -N:], Pp[:, -nx:]
                bwd = self.rts_step.mapaccum("rts_scan", K, 2, {})
                rev = _reverse_blocks
                Ms, Ps, Cr = bwd(mK, PK, rev(Mf, N), rev(Pf, nx), rev(Mp, N), rev(Pp, nx), rev(Ah, nx))
                means = ca.horzcat(rev(Ms, N), mK)
                covs = ca.horzcat(rev(Ps, nx), PK)
                cross = rev(Cr, nx)
            else:
                m, P, L = M1, s["P1"], ca.SX(0)
                filt = []
                for k in range(K):
                    yk = s["Y"][:, k * N:(k + 1) * N]
                    m_next, P_next, L, mf, Pf, Ah = self.kf_step_full(m, P, L, Theta[:, k], s["model"][:, k], yk)
                    filt.append((mf, Pf, m_next, P_next, Ah))
                    m, P = m_next, P_next
                ms, Ps = m, P
                means, covs, cross = [ms], [Ps], []
                for mf, Pf, mp, Pp, Ah in reversed(filt):
                    ms, Ps, cr = self.rts_step(ms, Ps, mf, Pf, mp, Pp, Ah)
                    means.append(ms)
                    covs.append(Ps)
                    cross.append(cr)
                means = ca.horzcat(*reversed(means))
                covs = ca.horzcat(*reversed(covs))
                cross = ca.horzcat(*reversed(cross))
            names = ["theta", "model", "Y", "m1", "P1"]
            return ca.Function(
                "smoother", [s[n] for n in names], [means, covs, cross, L], names, ["means", "covs", "cross_covs", "L"]
            )

        return self._function("smoother", build)

    def _expected_graph(self):
        """Return the symbols and the expression of ``𝓛(θ, θ^i) = Σ_k q_k`` (SPEC §5), built once."""
        if "expected" not in self._graphs:
            s = self._symbols(self._SYM)
            K, p = self.K, self.theta_layout.size
            Theta = ca.reshape(s["theta"], p, K)
            if self.construction == "mx":
                Q = ca.sum2(self.q_step.map(K)(Theta, s["model"], s["moments"]))
            else:
                Q = sum(self.q_step(Theta[:, k], s["model"][:, k], s["moments"][:, k]) for k in range(K))
            self._graphs["expected"] = (s, Q)
        return self._graphs["expected"]

    def _expected_io(self, outs, out_names):
        s, _ = self._expected_graph()
        names = ["theta", "model", "moments"]
        return [s[n] for n in names], outs, names, out_names

    @cached_property
    def expected(self) -> ca.Function:
        """Function ``(theta, model, moments) -> Q``: ``𝓛(θ, θ^i)`` of SPEC §5 (see :attr:`q_step`)."""

        def build():
            _, Q = self._expected_graph()
            return ca.Function("expected", *self._expected_io([Q], ["Q"]))

        return self._function("expected", build)

    @cached_property
    def expected_grad(self) -> ca.Function:
        """Function ``(theta, model, moments) -> (Q, grad)`` with ``grad = ∇_θ 𝓛(θ, θ^i)``."""

        def build():
            s, Q = self._expected_graph()
            return ca.Function("expected_grad", *self._expected_io([Q, ca.gradient(Q, s["theta"])], ["Q", "grad"]))

        return self._function("expected_grad", build)

    @cached_property
    def expected_hess(self) -> ca.Function:
        """Function ``(theta, model, moments) -> (Q, grad, H)``; ``H`` is sparse, block-diagonal in the steps."""

        def build():
            s, Q = self._expected_graph()
            H, g = ca.hessian(Q, s["theta"])
            return ca.Function("expected_hess", *self._expected_io([Q, g, H], ["Q", "grad", "H"]))

        return self._function("expected_hess", build)

    # -- numeric convenience --------------------------------------------------------------------
    def inputs(self, theta, model: TVLGModel, y, m1=None, P1=None) -> list:
        """Return ``[theta, model, Y, m1, P1]`` packed for :attr:`loglik` and the other filter Functions.

        ``theta`` may be a flat array or a controller (``to_theta()``); ``m1``, ``P1`` default to
        ``model.x1_mean``, ``model.x1_cov``; ``y`` is [K, ny] or [N, K, ny] with this N.
        """
        Y = pack_data(y)
        if Y.shape != (self.ny, self.K * self.N):
            raise ValueError(
                f"y must hold N={self.N} sequences of shape (K, ny) = ({self.K}, {self.ny}); got {np.shape(y)}"
            )
        m1 = model.x1_mean if m1 is None else m1
        P1 = model.x1_cov if P1 is None else P1
        return [self._theta(theta), self._model(model), Y, np.asarray(m1, float).reshape(-1, 1), np.asarray(P1, float)]

    def expected_inputs(self, theta, model: TVLGModel, moments: Moments) -> list:
        """Return ``[theta, model, moments]`` packed for :attr:`expected` and its derivatives."""
        mom = pack_moments(moments)
        if mom.shape != (self.moments_layout.size, self.K):
            raise ValueError(
                f"moments have the wrong shape for K={self.K}, nx={self.nx}, ny={self.ny}: packed {mom.shape}"
            )
        return [self._theta(theta), self._model(model), mom]

    def _theta(self, theta) -> np.ndarray:
        theta = np.asarray(theta.to_theta() if hasattr(theta, "to_theta") else theta, dtype=float).reshape(-1)
        if theta.shape != (self.n_theta,):
            raise ValueError(
                f"theta must have {self.n_theta} entries for K={self.K}, nx={self.nx}, nu={self.nu}; got {theta.size}"
            )
        return theta

    def _model(self, model: TVLGModel) -> np.ndarray:
        if (model.K, model.nx, model.nu, model.ny) != (self.K, self.nx, self.nu, self.ny):
            raise ValueError(
                f"model (K, nx, nu, ny) = {(model.K, model.nx, model.nu, model.ny)} does not match "
                f"{(self.K, self.nx, self.nu, self.ny)}"
            )
        return pack_model(model)

    def unpack_smoother(self, out) -> dict:
        """Return the :attr:`smoother` outputs as NumPy arrays in :class:`~.kalman.SmootherResult` shapes.

        Keys ``means`` [(N,) K+1, nx], ``covs`` [(N,) K+1, nx, nx], ``cross_covs`` [(N,) K, nx, nx],
        ``loglik`` (float: the sum over the sequences).
        """
        if isinstance(out, dict):
            out = [out[k] for k in ("means", "covs", "cross_covs", "L")]
        means = unpack_states(np.asarray(out[0]), self.N)
        covs, cross = unpack_covs(np.asarray(out[1])), unpack_covs(np.asarray(out[2]))
        if self.N > 1:
            covs = np.broadcast_to(covs, (self.N,) + covs.shape).copy()
            cross = np.broadcast_to(cross, (self.N,) + cross.shape).copy()
        return {"means": means, "covs": covs, "cross_covs": cross, "loglik": float(out[3])}


@lru_cache(maxsize=None)
def _cached(K, nx, nu, ny, N, construction, cache_dir):
    return SymbolicInference(K, nx, nu, ny, N=N, construction=construction, cache_dir=cache_dir)


def symbolic_inference(
    K: int, nx: int, nu: int, ny: int, N: int = 1, construction: str = "mx", cache_dir=None
) -> SymbolicInference:
    """Return the (cached) :class:`SymbolicInference` of one problem shape.

    Repeated calls with the same arguments return the same object, so each graph is built once
    per process; with ``cache_dir`` it is also built once per machine (serialized Functions).
    ``symbolic_inference.cache_clear()`` forgets the in-memory instances.
    """
    cache = None if cache_dir is None else str(cache_dir)
    return _cached(int(K), int(nx), int(nu), int(ny), int(N), str(construction), cache)


symbolic_inference.cache_clear = _cached.cache_clear


# ---------------------------------------------------------------------------------------------
# Generic LGSSM likelihood with known inputs (for the latent-state identification, SPEC §2.5)
# ---------------------------------------------------------------------------------------------
@lru_cache(maxsize=None)
def symbolic_lgssm_loglik(K: int, nx: int, ny: int, nu: int = 0, N: int = 1, construction: str = "mx") -> ca.Function:
    """Return the Function ``(params, Y, U, m1, P1) -> L`` of a generic :class:`LGSSM` (SPEC §4).

    ``params`` [n_lgssm, K] from :func:`pack_lgssm` (layout :func:`lgssm_layout`), ``Y``
    [ny, K·N] and ``U`` [nu, K·N] from :func:`pack_data`, ``m1`` [nx, 1], ``P1`` [nx, nx].
    Symbolic in the model, so ``casadi.gradient``/``hessian`` of it give exact derivatives for
    a direct maximum-likelihood fit. Cached per shape.
    """
    if construction not in CONSTRUCTIONS:
        raise ValueError(f"construction must be one of {CONSTRUCTIONS}, got {construction!r}")
    lay = lgssm_layout(nx, ny, nu)
    m, P, ll = ca.SX.sym("m", nx, N), ca.SX.sym("P", nx, nx), ca.SX.sym("ll")
    par, y, u = ca.SX.sym("params_k", lay.size), ca.SX.sym("y_k", ny, N), ca.SX.sym("u_k", nu, N)
    A, B, b = ca.reshape(par[lay.A], nx, nx), ca.reshape(par[lay.B], nx, nu), par[lay.b]
    C, D, d = ca.reshape(par[lay.C], ny, nx), ca.reshape(par[lay.D], ny, nu), par[lay.d]
    Q, R, S = ca.reshape(par[lay.Q], nx, nx), _sym(ca.reshape(par[lay.R], ny, ny)), ca.reshape(par[lay.S], nx, ny)
    bb = ca.repmat(b, 1, N) + (B @ u if nu else 0)
    dd = ca.repmat(d, 1, N) + (D @ u if nu else 0)
    _, _, mp, Pp, _, llk = _kf_step_sx(m, P, y, A, bb, C, dd, _sym(Q), R, S)
    step = ca.Function("lgssm_kf_step", [m, P, ll, par, y, u], [mp, Pp, ll + llk], {"cse": True})
    SYM = ca.MX if construction == "mx" else ca.SX
    Par, Y, U = SYM.sym("params", lay.size, K), SYM.sym("Y", ny, K * N), SYM.sym("U", nu, K * N)
    m1, P1 = SYM.sym("m1", nx), SYM.sym("P1", nx, nx)
    M1 = ca.repmat(m1, 1, N)
    if construction == "mx":
        _, _, LL = step.mapaccum("lgssm_scan", K, 3, {})(M1, P1, 0, Par, Y, U)
        L = LL[-1]
    else:
        mk, Pk, L = M1, P1, ca.SX(0)
        for k in range(K):
            mk, Pk, L = step(mk, Pk, L, Par[:, k], Y[:, k * N:(k + 1) * N], U[:, k * N:(k + 1) * N])
    return ca.Function("lgssm_loglik", [Par, Y, U, m1, P1], [L], ["params", "Y", "U", "m1", "P1"], ["L"])
