"""The per-shape collection of symbolic graphs: closed-loop likelihood, smoother, EM auxiliary function.

The graphs are parametric in the controller parameters ``θ`` (SPEC §3 layout, see
:func:`emgps_casadi.controllers.theta_step_layout`), the fitted model and the data, so one
graph serves every EM iteration of a problem shape. :func:`symbolic_inference` returns a cached
:class:`SymbolicInference` per shape; its casadi Functions are built on first use (optionally
saved to and loaded from a directory, :mod:`.function_cache`).

Construction (``construction=``):

- ``"mx"`` (default): every step is an SX Function (inverses done inside SX, ecosystem notes §2),
  chained by an MX ``mapaccum``; derivatives of the step are generated once and shared by all
  steps, so the covariance-block Hessian builds in about a second.
- ``"sx"``: the same SX step Functions inlined into one unrolled SX graph; faster to evaluate,
  slower to differentiate twice.

Argument conventions of the Functions (:mod:`.packing`; casadi matrices are column-major, and
sequences are laid out time-major: column ``k·N + n`` holds step ``k`` of sequence ``n``):

============  =====================  ===============================================
name          shape                  content
============  =====================  ===============================================
``theta``     [K·p, 1]               ``col(θ_1..θ_K)``, ``θ_k = (vec F_k, e_k, vech U_k)``
``model``     [n_model, K]           :func:`pack_model` (column k: step k's model)
``Y``         [ny, K·N]              :func:`pack_sequences`
``m1``        [nx, 1]                mean of ``x_1`` (shared by the sequences)
``P1``        [nx, nx]               covariance of ``x_1``
``moments``   [n_moments, K]         :func:`pack_moments` (column k: ``vec Φ_k, vec Ψ_k, vec S_k, N``)
============  =====================  ===============================================
"""

from __future__ import annotations

from functools import cached_property, lru_cache
from pathlib import Path

import casadi as ca
import numpy as np

from .. import controllers, numerics
from ..controllers import theta_step_layout
from ..numerics import symmetrise
from . import kernels, packing
from .function_cache import code_fingerprint, load_or_build
from .kalman import Moments
from .kernels import check_construction, closed_loop_sx, kf_step_sx, q_step_sx, rts_step_sx, scan_filter
from .lgssm import TVLGModel
from .packing import model_layout, moments_layout, pack_model, pack_moments, pack_sequences, unpack_covs, unpack_states
from ..errors import UsageError

GRAPH_CODE = (__file__, kernels.__file__, packing.__file__, controllers.__file__, numerics.__file__)
"""The source files that define the graphs (and the θ layout); their hash keys the disk cache."""


def _reverse_blocks(X, width: int):
    return ca.horzcat(*reversed(ca.horzsplit(X, width)))


class SymbolicInference:
    """CasADi Functions of the closed-loop likelihood and the EM auxiliary function, one shape.

    Obtain instances through :func:`symbolic_inference`, which caches them per shape. Every
    Function is built on first access (or loaded from ``cache_dir``) and then reused; the
    seconds each took are in :attr:`build_times`, and whether it was ``"built"`` or
    ``"loaded"`` in :attr:`sources`.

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
    theta_layout : ControllerThetaLayout
        Layout of one step's ``θ_k`` (size ``p``).
    n_theta : int
        ``K · p``.
    sigma_index : array [K · nu(nu+1)/2]
        Positions of the covariance parameters ``vech U_k`` (all k) in ``θ``.
    """

    def __init__(self, K: int, nx: int, nu: int, ny: int, N: int = 1, construction: str = "mx", cache_dir=None):
        check_construction(construction)
        for name, v in (("K", K), ("nx", nx), ("nu", nu), ("ny", ny), ("N", N)):
            if int(v) != v or v < 1:
                raise UsageError(f"{name} must be a positive integer, got {v}")
        self.K, self.nx, self.nu, self.ny, self.N = int(K), int(nx), int(nu), int(ny), int(N)
        self.construction = construction
        self.cache_dir = None if cache_dir is None else Path(cache_dir)
        self.theta_layout = theta_step_layout(nx, nu)
        self.model_layout = model_layout(nx, nu, ny)
        self.moments_layout = moments_layout(nx, ny)
        self.n_theta = self.K * self.theta_layout.size
        self.sigma_index = self.theta_layout.sigma_index(self.K)
        self.build_times: dict[str, float] = {}
        self.sources: dict[str, str] = {}
        self._graphs: dict = {}

    def __repr__(self) -> str:
        return (
            f"SymbolicInference(K={self.K}, nx={self.nx}, nu={self.nu}, ny={self.ny}, N={self.N}, "
            f"construction={self.construction!r})"
        )

    # -- caching ----------------------------------------------------------------------------
    def _key(self) -> str:
        shape = f"K{self.K}_nx{self.nx}_nu{self.nu}_ny{self.ny}_N{self.N}_{self.construction}"
        return f"{shape}_{code_fingerprint(*GRAPH_CODE)}"

    def _function(self, name: str, build) -> ca.Function:
        f, self.sources[name], self.build_times[name] = load_or_build(self.cache_dir, name, self._key(), build)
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
        """As :attr:`kf_step`, also returning ``m_{k|k}, P_{k|k}, Â_k, Q̂_k`` for the smoother."""
        return self._kf_step(full=True)

    def _kf_step(self, full: bool) -> ca.Function:
        nx, nu, ny, N = self.nx, self.nu, self.ny, self.N
        m, P, ll = ca.SX.sym("m", nx, N), ca.SX.sym("P", nx, nx), ca.SX.sym("ll")
        th = ca.SX.sym("theta_k", self.theta_layout.size)
        mod = ca.SX.sym("model_k", self.model_layout.size)
        y = ca.SX.sym("y_k", ny, N)
        Gamma, Pi = closed_loop_sx(th, mod, nx, nu, ny)
        A, b, C, d = Gamma[:nx, :nx], Gamma[:nx, nx], Gamma[nx:, :nx], Gamma[nx:, nx]
        Q, S, R = Pi[:nx, :nx], Pi[:nx, nx:], Pi[nx:, nx:]
        mf, Pf, mp, Pp, Ah, Qh, llk = kf_step_sx(m, P, y, A, ca.repmat(b, 1, N), C, ca.repmat(d, 1, N), Q, R, S)
        ins, in_names = [m, P, ll, th, mod, y], ["m", "P", "ll", "theta_k", "model_k", "y_k"]
        outs, out_names = [mp, Pp, ll + llk], ["m_next", "P_next", "ll_next"]
        if full:
            outs, out_names = outs + [mf, Pf, Ah, Qh], out_names + ["m_filt", "P_filt", "A_hat", "Q_hat"]
        return ca.Function("kf_step_full" if full else "kf_step", ins, outs, in_names, out_names, {"cse": True})

    @cached_property
    def rts_step(self) -> ca.Function:
        """SX Function of one RTS step (SPEC §4).

        ``(m_{k+1|K}, P_{k+1|K}, m_{k|k}, P_{k|k}, m_{k+1|k}, P_{k+1|k}, Â_k, Q̂_k) -> (m_{k|K}, P_{k|K}, cross_k)``;
        means have N columns.
        """
        nx, N = self.nx, self.N
        ms, Ps = ca.SX.sym("m_smooth_next", nx, N), ca.SX.sym("P_smooth_next", nx, nx)
        mf, Pf = ca.SX.sym("m_filt", nx, N), ca.SX.sym("P_filt", nx, nx)
        mp, Pp = ca.SX.sym("m_pred_next", nx, N), ca.SX.sym("P_pred_next", nx, nx)
        Ah, Qh = ca.SX.sym("A_hat", nx, nx), ca.SX.sym("Q_hat", nx, nx)
        out = rts_step_sx(ms, Ps, mf, Pf, mp, Pp, Ah, Qh)
        return ca.Function(
            "rts_step", [ms, Ps, mf, Pf, mp, Pp, Ah, Qh], list(out),
            ["m_smooth_next", "P_smooth_next", "m_filt", "P_filt", "m_pred_next", "P_pred_next", "A_hat", "Q_hat"],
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
        q = q_step_sx(th, mod, mom, self.nx, self.nu, self.ny)
        return ca.Function("q_step", [th, mod, mom], [q], ["theta_k", "model_k", "moments_k"], ["q"], {"cse": True})

    # -- graphs -----------------------------------------------------------------------------
    def _loglik_graph(self):
        """Return the symbols and the expression of ``L_θ(Y)`` (SPEC §4), built once."""
        if "loglik" not in self._graphs:
            s = self._symbols(self._SYM)
            Theta = ca.reshape(s["theta"], self.theta_layout.size, self.K)
            M1 = ca.repmat(s["m1"], 1, self.N)
            L = scan_filter(self.kf_step, self.construction, self.K, M1, s["P1"], Theta, s["model"], s["Y"])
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

    def _loglik_hessian_columns(self, index: np.ndarray):
        """Return ``(L, ∇L, ∇²L[:, index])`` as graphs: forward-over-reverse in the ``index`` directions only."""
        s, L = self._loglik_graph()
        g = ca.gradient(L, s["theta"])
        E = np.zeros((self.n_theta, index.size))
        E[index, np.arange(index.size)] = 1.0
        return L, g, ca.jtimes(g, s["theta"], ca.DM(E))

    @cached_property
    def loglik_hess_cov(self) -> ca.Function:
        """Function ``(theta, model, Y, m1, P1) -> H_cov``, the Hessian columns of the covariance parameters.

        ``H_cov = ∇²_θ L_θ(Y)[:, sigma_index]``, shape [K·p, K·nu(nu+1)/2] (forward-over-reverse
        in the ``vech U_k`` directions only, SPEC §7); its rows ``sigma_index`` are the principal
        covariance block.
        """

        def build():
            _, _, H = self._loglik_hessian_columns(self.sigma_index)
            return ca.Function("loglik_hess_cov", *self._loglik_io([H], ["H_cov"]))

        return self._function("loglik_hess_cov", build)

    @cached_property
    def mean_index(self) -> np.ndarray:
        """Positions of the mean parameters ``vec F_k, e_k`` (all k) in ``θ``: the complement of :attr:`sigma_index`."""
        return np.setdiff1d(np.arange(self.n_theta), self.sigma_index)

    @cached_property
    def loglik_hess_mean(self) -> ca.Function:
        """Function ``(theta, model, Y, m1, P1) -> (L, grad, H_mean)``: the Hessian block of the mean parameters.

        ``H_mean = ∇²_θ L_θ(Y)[mean_index][:, mean_index]`` (forward-over-reverse in the
        ``F, e`` directions only): what the Newton step of SPEC §7b needs, about 3/4 of the cost
        of :attr:`loglik_hess` at K = 30.
        """

        def build():
            L, g, H = self._loglik_hessian_columns(self.mean_index)
            H = symmetrise(H[self.mean_index.tolist(), :])
            return ca.Function("loglik_hess_mean", *self._loglik_io([L, g, H], ["L", "grad", "H_mean"]))

        return self._function("loglik_hess_mean", build)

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
                H = symmetrise(H)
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
                Mp, Pp, LL, Mf, Pf, Ah, Qh = fwd(M1, s["P1"], 0, Theta, s["model"], s["Y"])
                L = LL[-1]
                mK, PK = Mp[:, -N:], Pp[:, -nx:]
                bwd = self.rts_step.mapaccum("rts_scan", K, 2, {})
                rev = _reverse_blocks
                Ms, Ps, Cr = bwd(mK, PK, rev(Mf, N), rev(Pf, nx), rev(Mp, N), rev(Pp, nx), rev(Ah, nx), rev(Qh, nx))
                means = ca.horzcat(rev(Ms, N), mK)
                covs = ca.horzcat(rev(Ps, nx), PK)
                cross = rev(Cr, nx)
            else:
                m, P, L = M1, s["P1"], ca.SX(0)
                filt = []
                for k in range(K):
                    yk = s["Y"][:, k * N:(k + 1) * N]
                    m_next, P_next, L, mf, Pf, Ah, Qh = self.kf_step_full(m, P, L, Theta[:, k], s["model"][:, k], yk)
                    filt.append((mf, Pf, m_next, P_next, Ah, Qh))
                    m, P = m_next, P_next
                ms, Ps = m, P
                means, covs, cross = [ms], [Ps], []
                for mf, Pf, mp, Pp, Ah, Qh in reversed(filt):
                    ms, Ps, cr = self.rts_step(ms, Ps, mf, Pf, mp, Pp, Ah, Qh)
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
        Y = pack_sequences(y)
        if Y.shape != (self.ny, self.K * self.N):
            raise UsageError(
                f"y must hold N={self.N} sequences of shape (K, ny) = ({self.K}, {self.ny}); got {np.shape(y)}"
            )
        m1 = model.x1_mean if m1 is None else m1
        P1 = model.x1_cov if P1 is None else P1
        return [self._theta(theta), self._model(model), Y, np.asarray(m1, float).reshape(-1, 1), np.asarray(P1, float)]

    def expected_inputs(self, theta, model: TVLGModel, moments: Moments) -> list:
        """Return ``[theta, model, moments]`` packed for :attr:`expected` and its derivatives."""
        mom = pack_moments(moments)
        if mom.shape != (self.moments_layout.size, self.K):
            raise UsageError(
                f"moments have the wrong shape for K={self.K}, nx={self.nx}, ny={self.ny}: packed {mom.shape}"
            )
        return [self._theta(theta), self._model(model), mom]

    def _theta(self, theta) -> np.ndarray:
        theta = np.asarray(theta.to_theta() if hasattr(theta, "to_theta") else theta, dtype=float).reshape(-1)
        if theta.shape != (self.n_theta,):
            raise UsageError(
                f"theta must have {self.n_theta} entries for K={self.K}, nx={self.nx}, nu={self.nu}; got {theta.size}"
            )
        return theta

    def _model(self, model: TVLGModel) -> np.ndarray:
        if (model.K, model.nx, model.nu, model.ny) != (self.K, self.nx, self.nu, self.ny):
            raise UsageError(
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
