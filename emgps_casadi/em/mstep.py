"""The M-step as one IPOPT NLP with the exact Hessian (SPEC §5).

The auxiliary function separates over time steps, so the NLP maps one SX kernel
``q_k(θ_k, params_k)`` over ``k`` with the smoothed moments passed as parameters; its Hessian
is exact and block-diagonal. The NLP is built once per problem shape and reused by every
iteration (:func:`mstep_solver` caches it).

Kernels (``latent=``):

- ``"state"``: ``q_k`` of ``𝓛(θ, θ^i)`` (SPEC §5, actions marginalised), from
  :attr:`emgps_casadi.inference.SymbolicInference.q_step`; ``params_k`` = model column and
  moments column.
- ``"state-action"``: ``E log N(u_k; G_k z̄_k, Σ_k)`` with the action moments of
  :func:`~emgps_casadi.em.closed_form.action_moments`; it has a closed-form maximiser, which
  the tests use as a cross-check.

Safeguards (SPEC §5 [fill]): bounds ``U_k[i, i] ≥ chol_floor`` and, optionally, an
inverse-Wishart prior ``-(a/2)(log det Σ_k + s·tr Σ_k⁻¹)`` (mode ``s·I``), which keeps EM
monotone in the log posterior. The constraint row ``g_k = tr Σ_k = ‖U_k‖²_F`` is always present
and bounded only for the trace-constrained update (SPEC §7 alternative).
"""

from __future__ import annotations

import time
from functools import lru_cache
from typing import NamedTuple

import casadi as ca
import numpy as np
import scipy.linalg as sla

from ..controllers import LinearGaussianController, theta_step_layout, theta_step_sx
from ..numerics import LOG_2PI
from ..inference import Moments, TVLGModel, pack_model, pack_moments, symbolic_inference
from .closed_form import ActionMoments
from ..errors import UsageError



class MStepResult(NamedTuple):
    """The M-step's solution and IPOPT's statistics."""

    controller: LinearGaussianController
    objective: float
    """The maximised auxiliary function (plus log prior) at the solution."""
    status: str
    success: bool
    iterations: int
    seconds: float


def _log_iw_prior_sx(U, nu: int, dof: float, scale: float):
    """``-(a/2)(log det Σ + s tr Σ⁻¹)`` with ``Σ = UᵀU``; its maximiser is ``Σ = s I``."""
    logdet = 2.0 * ca.sum1(ca.log(ca.diag(U)))
    Uinv = ca.solve(U, ca.SX.eye(nu))  # upper-triangular solve, small and exact in SX
    tr_inv = ca.sumsqr(Uinv)  # tr Σ⁻¹ = ‖U⁻¹‖²_F
    return -0.5 * dof * (logdet + scale * tr_inv)


def _state_action_q_sx(theta_k, par, nx: int, nu: int):
    n1 = nx + 1
    Euu = ca.reshape(par[: nu * nu], nu, nu)
    Euz = ca.reshape(par[nu * nu : nu * nu + nu * n1], nu, n1)
    o = nu * nu + nu * n1
    S = ca.reshape(par[o : o + n1 * n1], n1, n1)
    N = par[o + n1 * n1]
    measurement_variance = par[o + n1 * n1 + 1 : o + n1 * n1 + 1 + nx]
    F, e, U = theta_step_sx(theta_k, nx, nu)
    G = ca.horzcat(F, e)
    # the action noise of a controller acting on measured states: Σ + F diag(ϖ) Fᵀ
    Sig = U.T @ U + F @ ca.diag(measurement_variance) @ F.T
    W = Euu - G @ Euz.T - Euz @ G.T + G @ S @ G.T
    L = ca.chol(Sig)  # upper factor, Sig = LᵀL, exact in SX for these small sizes
    Linv = ca.solve(L, ca.SX.eye(nu))
    logdet = 2.0 * ca.sum1(ca.log(ca.diag(L)))
    tr = ca.trace(Linv.T @ W @ Linv)  # tr(Σ⁻¹ W)
    return -0.5 * (N * (nu * LOG_2PI + logdet) + tr)


def pack_action_moments(am: ActionMoments, measurement_variance) -> np.ndarray:
    """Return the u-latent kernel's parameter columns [nu² + nu(nx+1) + (nx+1)² + 1 + nx, K]."""
    K, nx = am.S.shape[0], am.S.shape[1] - 1
    vec = lambda a: np.stack([m.reshape(-1, order="F") for m in a])  # noqa: E731
    cols = [vec(am.Euu), vec(am.Euz), vec(am.S), np.full((K, 1), float(am.N)),
            np.broadcast_to(np.asarray(measurement_variance, dtype=float), (K, nx))]
    return np.concatenate(cols, axis=1).T


class MStepSolver:
    """One IPOPT NLP over ``θ = col(θ_1..θ_K)`` for a problem shape; built once, solved many times."""

    def __init__(self, K: int, nx: int, nu: int, ny: int, latent: str, iw_dof: float, iw_scale: float,
                 tol: float, max_iter: int):
        self.K, self.nx, self.nu, self.ny, self.latent = K, nx, nu, ny, latent
        self.has_prior = iw_dof > 0
        lay = theta_step_layout(nx, nu)
        self.layout = lay
        p = lay.size
        th = ca.SX.sym("theta_k", p)
        if latent == "state":
            sym = symbolic_inference(K, nx, nu, ny)
            n_model, n_mom = sym.model_layout.size, sym.moments_layout.size
            par = ca.SX.sym("params_k", n_model + n_mom)
            q = sym.q_step(th, par[:n_model], par[n_model:])
        elif latent == "state-action":
            n1 = nx + 1
            par = ca.SX.sym("params_k", nu * nu + nu * n1 + n1 * n1 + 1 + nx)
            q = _state_action_q_sx(th, par, nx, nu)
        else:
            raise UsageError(f"latent: unknown value {latent!r} (choose from state, state-action)")
        U = theta_step_sx(th, nx, nu)[2]
        prior = _log_iw_prior_sx(U, nu, iw_dof, iw_scale) if iw_dof > 0 else ca.SX(0.0)
        kernel = ca.Function("q_k", [th, par], [q + prior, prior, ca.sumsqr(U)], {"cse": True})
        # Per-step Hessians: the auxiliary function separates over k, so its Hessian is the
        # block diagonal of these (cheap to build, unlike a Hessian of the expanded NLP).
        H_k, _ = ca.hessian(q + prior, th)
        Hp_k, gp_k = ca.hessian(prior, th)
        self._kernel = kernel.map(K)
        self._kernel_hess = ca.Function("q_k_hess", [th, par], [H_k, Hp_k], {"cse": True}).map(K)
        self._prior_grad = ca.Function("prior_grad", [th], [gp_k], {"cse": True}).map(K)
        self.n_params = par.numel()

        theta = ca.MX.sym("theta", K * p)
        params = ca.MX.sym("params", self.n_params * K)
        q_all, _, tr_all = self._kernel(ca.reshape(theta, p, K), ca.reshape(params, self.n_params, K))
        nlp = {"x": theta, "p": params, "f": -ca.sum2(q_all), "g": tr_all.T}
        opts = {
            # not expanded: the Hessian stays a map of the kernel's, built in about 1 s instead of
            # 3.6 s for the expanded graph's (K = 30), for a solve about 10 % slower (measured)
            "expand": False,
            "print_time": False,
            "ipopt.print_level": 0,
            "ipopt.sb": "yes",
            "ipopt.tol": tol,
            "ipopt.max_iter": max_iter,
            "ipopt.hessian_approximation": "exact",
        }
        t0 = time.perf_counter()
        try:
            self.solver = ca.nlpsol("mstep", "ipopt", nlp, opts)
        except RuntimeError as err:
            raise RuntimeError(f"M-step (IPOPT): building the NLP failed at K={K}: {err}") from err
        self.build_seconds = time.perf_counter() - t0
        # bounds: the Cholesky diagonal is floored; off-diagonals and gains are free
        self._diag = lay.chol_diag_index(K)
        self._chol = lay.sigma_index(K)

    @property
    def sigma_index(self) -> np.ndarray:
        """Positions of the ``vech U_k`` entries in ``θ``, time-major (``σ = col_k vech U_k``)."""
        return self._chol

    def params(self, model: TVLGModel, moments: Moments | None = None, action_moments=None) -> np.ndarray:
        """Return the flat parameter vector of the NLP for this kernel."""
        if self.latent == "state":
            cols = np.vstack([pack_model(model), pack_moments(moments)])
        else:
            cols = pack_action_moments(action_moments, model.measurement_variance)
        return cols.reshape(-1, order="F")

    @property
    def diag_index(self) -> np.ndarray:
        """Positions of the Cholesky diagonal entries ``U_k[j, j]`` in ``θ`` (the floored ones)."""
        return self._diag

    def solve(self, theta0: np.ndarray, params: np.ndarray, chol_floor: float, fix_covariance: bool = False,
              trace_bound: np.ndarray | None = None, fix_mean: bool = False) -> tuple[np.ndarray, dict]:
        """Return ``(θ*, stats)`` maximising the auxiliary function from ``θ0``.

        ``fix_covariance`` holds every ``vech U_k`` at ``θ0`` (the ECM step); ``fix_mean`` holds
        every ``F_k, e_k`` (the covariance-only M-step); ``trace_bound`` [K] imposes
        ``tr Σ_k ≤ trace_bound[k]``.
        """
        n = theta0.size
        lbx = np.full(n, -np.inf)
        ubx = np.full(n, np.inf)
        lbx[self._diag] = chol_floor
        x0 = theta0.copy()
        x0[self._diag] = np.maximum(x0[self._diag], chol_floor)
        if fix_covariance:
            lbx[self._chol] = ubx[self._chol] = x0[self._chol]
        if fix_mean:
            mean = np.setdiff1d(np.arange(n), self._chol)
            lbx[mean] = ubx[mean] = x0[mean]
        ubg = np.full(self.K, np.inf) if trace_bound is None else np.asarray(trace_bound, float)
        t0 = time.perf_counter()
        try:
            sol = self.solver(x0=x0, p=params, lbx=lbx, ubx=ubx, lbg=-np.inf, ubg=ubg)
        except RuntimeError as err:
            # an unconverged solve returns with its status; raising means the call itself broke
            raise RuntimeError(f"M-step (IPOPT) failed at K={self.K}: {err}") from err
        seconds = time.perf_counter() - t0
        st = self.solver.stats()
        theta = np.asarray(sol["x"]).reshape(-1)
        objective = -float(sol["f"])
        if trace_bound is not None:
            # IPOPT relaxes bounds by ~1e-8 (bound_relax_factor); rescale U_k so that
            # tr Σ_k ≤ bound holds exactly, as Theorem VI.4's bookkeeping needs.
            steps = theta.reshape(self.K, self.layout.size)
            tr = np.sum(steps[:, self.layout.chol] ** 2, axis=1)
            over = tr > ubg
            if np.any(over):
                steps[over, self.layout.chol] *= np.sqrt(ubg[over] / tr[over])[:, None]
                theta = steps.reshape(-1)
                objective = self.objective(theta, params)
        stats = {
            "status": st["return_status"],
            "success": bool(st["success"]),
            "iterations": int(st["iter_count"]),
            "seconds": seconds,
            "objective": objective,
        }
        return theta, stats

    def _steps(self, theta, params):
        p = self.layout.size
        P = np.zeros((self.n_params, self.K)) if params is None else np.reshape(params, (self.n_params, self.K), order="F")
        return np.reshape(theta, (p, self.K), order="F"), P

    def block_hessians(self, theta: np.ndarray, params: np.ndarray) -> np.ndarray:
        """Return the per-step blocks ``∇²_{θ_k} q_k`` [K, p, p] of the auxiliary function's Hessian."""
        return self._block_hessians(theta, params)[0]

    def _block_hessians(self, theta, params):
        H, Hp = self._kernel_hess(*self._steps(theta, params))
        p = self.layout.size
        split = lambda M: np.asarray(M).reshape(p, self.K, p).transpose(1, 0, 2)  # noqa: E731
        return split(H), split(Hp)

    def hessian(self, theta: np.ndarray, params: np.ndarray) -> np.ndarray:
        """Return the dense exact Hessian ``∇²_θ`` of the auxiliary function (plus log prior)."""
        return sla.block_diag(*self._block_hessians(theta, params)[0])

    def objective(self, theta: np.ndarray, params: np.ndarray) -> float:
        """Return the auxiliary function (plus log prior) at ``θ``."""
        return float(np.sum(np.asarray(self._kernel(*self._steps(theta, params))[0])))

    def log_prior(self, theta: np.ndarray) -> float:
        """Return the inverse-Wishart log prior of ``θ``'s covariances (0 without a prior)."""
        if not self.has_prior:  # the kernel's prior output is the constant 0: skip its evaluation
            return 0.0
        return float(np.sum(np.asarray(self._kernel(*self._steps(theta, None))[1])))

    def prior_gradient(self, theta: np.ndarray) -> np.ndarray:
        """Return the gradient of the log prior [K·p] (zeros without a prior)."""
        G = np.asarray(self._prior_grad(np.reshape(theta, (self.layout.size, self.K), order="F")))
        return G.reshape(-1, order="F")

    def prior_hessian(self, theta: np.ndarray) -> np.ndarray:
        """Return the dense Hessian of the log prior (zeros without a prior)."""
        return sla.block_diag(*self._block_hessians(theta, None)[1])


@lru_cache(maxsize=32)
def _cached_solver(K, nx, nu, ny, latent, iw_dof, iw_scale, tol, max_iter) -> MStepSolver:
    return MStepSolver(K, nx, nu, ny, latent, iw_dof, iw_scale, tol, max_iter)


def mstep_solver(K: int, nx: int, nu: int, ny: int, latent: str = "state", iw_dof: float = 0.0,
                 iw_scale: float = 0.1, tol: float = 1e-10, max_iter: int = 200) -> MStepSolver:
    """Return the cached :class:`MStepSolver` of a problem shape and its options."""
    return _cached_solver(int(K), int(nx), int(nu), int(ny), str(latent), float(iw_dof), float(iw_scale),
                          float(tol), int(max_iter))
