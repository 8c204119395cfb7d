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
from typing import NamedTuple

import casadi as ca
import numpy as np

from ..casadi_buffers import BufferedCall
from ..compiled_kernels import compiled
from ..controllers import theta_step_layout
from ..errors import UsageError
from .kernels import closed_loop_sx, kf_step_sx
from .lgssm import TVLGModel
from .packing import model_layout, pack_model, pack_sequences

COMPILE_MODES = ("deferred", "now", "never")
"""How :class:`FilterHessian` evaluates its per-step kernels: ``"deferred"`` loads the compiled ones the
kernel cache holds and compiles the others after :data:`COMPILE_AFTER` calls; ``"now"`` compiles them
at construction; ``"never"`` keeps casadi's virtual machine."""

COMPILE_AFTER = 100
"""Calls after which a deferred instance compiles its kernels: about seven EM iterations (five Hessians
and ten likelihoods each), so a learning run repays the compiler's seconds (about 40 s for a shape of
4 states and 2 actions, once per machine) and a short fit or a test's one-off shape never compiles (with 20,
a cold test suite compiled the kernels of 7 shapes)."""

_BLOCK_ROWS = 256
"""Rows of ``Z`` (steps × per-step rows) per matrix product of the assembly: large enough for the
product to run at BLAS speed, small enough to keep two blocks of ``n`` columns in cache-sized memory."""


class _Stages(NamedTuple):
    """What :meth:`FilterHessian._stages` computes, per step ``k`` and sequence ``n``."""

    L: float
    grad: np.ndarray
    """[K, p]: ``∇_{θ_k} L``."""
    M: np.ndarray
    """[K, nx, N]: the predicted means ``m_k``."""
    Pv: np.ndarray
    """[K, nx²]: ``vec P_k``."""
    Jm: np.ndarray
    """[K, N, nx, nx + nx² + p]: ``∂m_{k+1}/∂(m_k, vec P_k, θ_k)``."""
    gl: np.ndarray
    """[K, N, nx + nx² + p]: ``∇ℓ_k`` in ``(m_k, vec P_k, θ_k)``."""
    JP: np.ndarray
    """[K, nx², nx² + p]: ``∂ vec P_{k+1}/∂(vec P_k, θ_k)``."""
    Ws: np.ndarray
    """[K, N, nz, nz]: the Hessian of ``ℓ_k + λ_mᵀ m_{k+1}`` in one sequence's ``(m_k, vec P_k, θ_k)``."""
    Wc: np.ndarray
    """[K, nx² + p, nx² + p]: the Hessian of ``λ_Pᵀ vec P_{k+1}`` in ``(vec P_k, θ_k)``."""


class StageModel(NamedTuple):
    """The second-order model of ``L_θ(Y)`` stage by stage (:meth:`FilterHessian.stage_model`).

    ``q`` parameters move per step, ``ns = N·nx + nx²`` is the joint filter state's size.
    """

    L: float
    grad: np.ndarray
    """[K, q]: ``∇_{θ_k} L`` (the reduced gradient)."""
    A: np.ndarray
    """[K, ns, ns]: ``∂s_{k+1}/∂s_k``."""
    B: np.ndarray
    """[K, ns, q]: ``∂s_{k+1}/∂θ_k``."""
    Wss: np.ndarray
    """[K, ns, ns]: the stage Lagrangian's Hessian in ``s_k``."""
    Wst: np.ndarray
    """[K, ns, q]: … in ``(s_k, θ_k)``."""
    Wtt: np.ndarray
    """[K, q, q]: … in ``θ_k``."""
    ls: np.ndarray
    """[K, ns]: ``∇_s ℓ_k``."""
    lt: np.ndarray
    """[K, q]: ``∇_θ ℓ_k``."""


class FilterHessian:
    """``L_θ(Y)``, its gradient and its exact Hessian for one shape ``(K, nx, nu, ny)``, any N.

    Obtain instances through :func:`filter_hessian` (cached per shape). Building the per-step
    derivative Functions takes a fraction of a second; they are independent of K and N, and are
    evaluated as compiled C (:mod:`~emgps_casadi.compiled_kernels`; ``compile`` is one of
    :data:`COMPILE_MODES`).
    """

    def __init__(self, K: int, nx: int, nu: int, ny: int, compile: str = "deferred"):
        if compile not in COMPILE_MODES:
            raise UsageError(f"compile must be one of {COMPILE_MODES}, got {compile!r}")
        self.K, self.nx, self.nu, self.ny = K, nx, nu, ny
        self.compile, self.calls = compile, 0
        self._sources: dict = {}  # the interpreted Functions, by attribute

        def kernel(fn, attr=None):
            if attr is not None:
                self._sources[attr] = fn
            return fn if compile == "never" else compiled(fn, build=compile == "now")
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
        self._seq = kernel(ca.Function("seq_step", [m, Pv, th, mod, y],
                                [mp, ll, ca.densify(ca.jacobian(mp, z_seq)), ca.gradient(ll, z_seq)], opts), "_seq")
        # the covariance recursion: P_{k+1|k} and its Jacobian in (P, θ_k) (data-free)
        self._cov = kernel(ca.Function("cov_step", [Pv, th, mod], [Ppv, ca.densify(ca.jacobian(Ppv, z_cov))], opts), "_cov")
        # second order: the Hessians of the stage Lagrangians
        H_seq, _ = ca.hessian(ll + ca.dot(lam_m, mp), z_seq)
        H_cov, _ = ca.hessian(ca.dot(lam_P, Ppv), z_cov)
        self._seq_hess = kernel(ca.Function("seq_hess", [m, Pv, th, mod, y, lam_m], [ca.densify(H_seq)], opts), "_seq_hess")
        self._cov_hess = kernel(ca.Function("cov_hess", [Pv, th, mod, lam_P], [ca.densify(H_cov)], opts), "_cov_hess")
        self._kernel = kernel
        self._maps: dict = {}
        self._loglik_passes: dict = {}

    @property
    def kernels_compiled(self) -> bool:
        """Whether every kernel this instance has built runs as compiled C (not casadi's virtual machine)."""
        return all(getattr(self, attr) is not fn for attr, fn in self._sources.items())

    def _count_call(self) -> None:
        """Compile the kernels not in the cache once this instance has been called often enough."""
        self.calls += 1
        if self.compile == "deferred" and self.calls == COMPILE_AFTER:
            for attr, fn in self._sources.items():
                setattr(self, attr, compiled(fn))
            self._maps.clear()
            self._loglik_passes.clear()

    def _mapped(self, name: str, n: int, shared=()) -> BufferedCall:
        """``name`` mapped over ``n`` columns; the inputs ``shared`` are given once, not repeated."""
        key = (name, n, tuple(shared))
        if key not in self._maps:
            fn = getattr(self, name)
            self._maps[key] = BufferedCall(fn.map(f"{fn.name()}_{n}", "serial", n, list(shared), []))
        return self._maps[key]

    def _loglik_pass(self, N: int) -> BufferedCall:
        """The filter over the horizon for ``N`` sequences: a ``mapaccum`` over the K steps of the
        (compiled) one-sequence step mapped over the sequences, and the shared covariance step."""
        if N not in self._loglik_passes:
            if "_loglik_seq" not in self._sources:  # built on the first loglik call
                nx, nu, ny, p = self.nx, self.nu, self.ny, self.p
                m, Pv, y = ca.SX.sym("m", nx), ca.SX.sym("P", nx * nx), ca.SX.sym("y_k", ny)
                th, mod = ca.SX.sym("theta_k", p), ca.SX.sym("model_k", model_layout(nx, nu, ny).size)
                Gamma, Pi = closed_loop_sx(th, mod, nx, nu, ny)
                A, b, C, d = Gamma[:nx, :nx], Gamma[:nx, nx], Gamma[nx:, :nx], Gamma[nx:, nx]
                Q, S, R = Pi[:nx, :nx], Pi[:nx, nx:], Pi[nx:, nx:]
                _, _, mp, Pp, _, _, ll = kf_step_sx(m, ca.reshape(Pv, nx, nx), y, A, b, C, d, Q, R, S)
                opts = {"cse": True}
                self._loglik_seq = self._kernel(ca.Function("loglik_seq", [m, Pv, th, mod, y], [mp, ll], opts),
                                                "_loglik_seq")
                self._loglik_cov = self._kernel(ca.Function("loglik_cov", [Pv, th, mod], [ca.vec(Pp)], opts),
                                                "_loglik_cov")
            seq, cov = self._loglik_seq, self._loglik_cov
            nx, n_mod = self.nx, model_layout(self.nx, self.nu, self.ny).size
            s = ca.MX.sym("s", nx * N + nx * nx)
            th, mod, y = ca.MX.sym("theta_k", self.p), ca.MX.sym("model_k", n_mod), ca.MX.sym("y_k", self.ny, N)
            Pv = s[nx * N:]
            # the sequences share (P, θ_k, model_k) and their ℓ_k are summed
            Mp, ll = seq.map(N, [False, True, True, True, False], [False, True])(ca.reshape(s[:nx * N], nx, N), Pv, th, mod, y)
            step = ca.Function(f"loglik_step_{N}", [s, th, mod, y], [ca.vertcat(ca.vec(Mp), cov(Pv, th, mod)), ll])
            self._loglik_passes[N] = BufferedCall(step.mapaccum(f"loglik_{N}_{self.K}", self.K))
        return self._loglik_passes[N]

    def loglik(self, theta, model: TVLGModel, y, m1=None, P1=None) -> float:
        """Return ``L_θ(Y)`` alone (the value of :meth:`__call__`, by one compiled pass over the horizon)."""
        theta, Y, N, Theta, Mod, m1, P1 = self._inputs(theta, model, y, m1, P1)
        self._count_call()
        s0 = np.concatenate([np.tile(m1, N), P1.reshape(-1, order="F")])
        return float(np.sum(self._loglik_pass(N)(s0, Theta, Mod, Y)[1]))

    def _inputs(self, theta, model, y, m1, P1):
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
        m1 = np.asarray(model.x1_mean if m1 is None else m1, float).reshape(nx)
        P1 = np.asarray(model.x1_cov if P1 is None else P1, float)
        return theta, Y, Y.shape[1] // K, theta.reshape(K, p).T, pack_model(model), m1, P1

    def _stages(self, Theta, Mod, Y, N, m1, P1) -> "_Stages":
        """The filter's forward pass with each step's first derivatives, the adjoints, the gradient
        and every step's Lagrangian Hessian (the parts of the reduced Hessian that are linear in K)."""
        K, nx, p = self.K, self.nx, self.p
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
        return _Stages(L, grad, M, Pv, Jm, gl, JP, Ws, Wc)

    def stage_model(self, theta, model: TVLGModel, y, m1=None, P1=None, local=None) -> "StageModel":
        """Return the stage-wise second-order model of ``L_θ(Y)`` around ``θ``, in time linear in K.

        The filter is the recursion ``s_{k+1} = A_k s_k + …`` on the joint state ``s_k = (m_k^1..m_k^N,
        vec P_k)``. Its reduced Hessian ``∇²L = Σ_k Z_kᵀ W_k Z_k`` (see the module docstring) is the
        Hessian of the equality-constrained quadratic program over ``(δs_k, δθ_k)`` with the
        linearised recursion ``δs_{k+1} = A_k δs_k + B_k δθ_k`` (``δs_1 = 0``), the stage gradients
        ``ℓ`` and the stage Lagrangians' Hessians ``W_k``: Newton's step on ``L`` is that program's
        solution, which a Riccati recursion finds in O(K) (Dunn and Bertsekas 1989;
        :mod:`~emgps_casadi.em.stagewise`). ``local`` picks the positions inside each ``θ_k``
        that move (default: all).
        """
        K, nx, p = self.K, self.nx, self.p
        theta, Y, N, Theta, Mod, m1, P1 = self._inputs(theta, model, y, m1, P1)
        self._count_call()
        loc = np.arange(p) if local is None else np.asarray(local, dtype=int)
        st = self._stages(Theta, Mod, Y, N, m1, P1)
        nm, nP, q = nx, nx * nx, loc.size
        sm, sP, sth = slice(0, nm), slice(nm, nm + nP), nm + nP + loc
        cth = nP + loc  # the covariance step's θ columns
        ns = N * nx + nP
        rows = np.arange(N)[:, None] * nx + np.arange(nx)  # the rows of each sequence's mean in s
        A = np.zeros((K, ns, ns))
        B = np.empty((K, ns, q))
        Wss = np.zeros((K, ns, ns))
        Wst = np.empty((K, ns, q))
        for n in range(N):
            r = rows[n]
            A[:, r[:, None], r[None, :]] = st.Jm[:, n][:, :, sm]
            A[:, r, N * nx:] = st.Jm[:, n][:, :, sP]
            B[:, r] = st.Jm[:, n][:, :, sth]
            Wss[:, r[:, None], r[None, :]] = st.Ws[:, n][:, sm, sm]
            Wss[:, r, N * nx:] = st.Ws[:, n][:, sm, sP]
            Wss[:, N * nx:, r] = st.Ws[:, n][:, sP, sm]
            Wst[:, r] = st.Ws[:, n][:, sm][:, :, sth]
        A[:, N * nx:, N * nx:] = st.JP[:, :, :nP]
        B[:, N * nx:] = st.JP[:, :, cth]
        Wss[:, N * nx:, N * nx:] = st.Ws[:, :, sP, sP].sum(1) + st.Wc[:, :nP, :nP]
        Wst[:, N * nx:] = st.Ws[:, :, sP][:, :, :, sth].sum(1) + st.Wc[:, :nP][:, :, cth]
        Wtt = st.Ws[:, :, sth][:, :, :, sth].sum(1) + st.Wc[:, cth][:, :, cth]
        ls = np.concatenate([st.gl[:, :, sm].reshape(K, N * nx), st.gl[:, :, sP].sum(1)], axis=1)
        lt = st.gl[:, :, sth].sum(1)
        return StageModel(L=st.L, grad=st.grad[:, loc], A=A, B=B, Wss=Wss, Wst=Wst, Wtt=Wtt, ls=ls, lt=lt)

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
        theta, Y, N, Theta, Mod, m1, P1 = self._inputs(theta, model, y, m1, P1)
        self._count_call()
        index = np.arange(K * p) if index is None else np.asarray(index, dtype=int)
        L, grad, M, Pv, Jm, _, JP, Ws, Wc = self._stages(Theta, Mod, Y, N, m1, P1)
        grad = grad.reshape(-1)[index]
        nm, nP = nx, nx * nx
        sm = slice(0, nm)

        # -- the reduced Hessian: forward sensitivities T_k, assembled in blocks of steps ----------
        # Z_k = [T_k; E_k] has a row per sequence state entry, per entry of P and per θ_k entry; its
        # columns past the directions of steps ≤ k are zero. Each step's Z_k and W_k Z_k go into a
        # block of steps, and H += Zᵀ (W Z) is one matrix product per block, over the block's
        # nonzero columns.
        n = index.size
        step_of, local = np.divmod(index, p)
        if np.any(np.diff(step_of) < 0):
            raise UsageError("index must list the parameters in time order (as θ does)")
        ends = np.searchsorted(step_of, np.arange(K), side="right")  # directions of steps ≤ k
        rows_m, nzs = N * nx, nP + p  # the sequences' rows, the shared rows (P, θ_k)
        nzf = rows_m + nzs
        block = max(1, _BLOCK_ROWS // nzf)
        Zb = np.zeros((block, nzf, n))
        WZb = np.zeros((block, nzf, n))
        Tm = np.zeros((N, nx, n))
        TP = np.zeros((nP, n))
        H = np.zeros((n, n))
        first = 0  # the block's first step
        for k in range(K):
            c = int(ends[k])
            j = k - first
            if c:
                tm = Tm[:, :, :c]
                Za = Zb[j, rows_m:, :c]  # the shared rows: T_P, then E_k
                Za[:nP] = TP[:, :c]
                own = np.arange(ends[k - 1] if k else 0, c)
                Za[nP + local[own], own] = 1.0
                Zb[j, :rows_m, :c] = tm.reshape(rows_m, c)
                W = Ws[k]
                Wmm, Wma, Waa = W[:, sm, sm], W[:, sm, nm:], W[:, nm:, nm:]
                WZb[j, :rows_m, :c] = (np.einsum("nij,njc->nic", Wmm, tm) + Wma @ Za).reshape(rows_m, c)
                Wa = Waa.sum(0)
                Wa += Wc[k]
                WZb[j, rows_m:, :c] = np.einsum("nia,nic->ac", Wma, tm) + Wa @ Za
                # T_{k+1} = ∂f/∂s T_k + ∂f/∂θ_k E_k
                J = Jm[k]
                Tm[:, :, :c] = np.einsum("nij,njc->nic", J[:, :, sm], tm) + J[:, :, nm:] @ Za
                TP[:, :c] = JP[k] @ Za
            if j == block - 1 or k == K - 1:
                cb = c  # the block's last step has the most nonzero columns
                if cb:
                    Z = Zb[: j + 1, :, :cb].reshape(-1, cb)
                    H[:cb, :cb] += Z.T @ WZb[: j + 1, :, :cb].reshape(-1, cb)
                Zb[: j + 1] = 0.0
                WZb[: j + 1] = 0.0
                first = k + 1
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
