"""The log-likelihood of a generic :class:`LGSSM` with known inputs as a casadi graph (SPEC §2.5, §4).

Symbolic in the model, so ``casadi.gradient``/``hessian`` of it give exact derivatives for a
direct maximum-likelihood fit (the latent-state identification).
"""

from __future__ import annotations

from functools import lru_cache

import casadi as ca

from ..numerics import symmetrise
from .kernels import check_construction, kf_step_sx, scan_filter
from .packing import lgssm_layout


@lru_cache(maxsize=None)
def symbolic_lgssm_loglik(K: int, nx: int, ny: int, nu: int = 0, N: int = 1, construction: str = "mx") -> ca.Function:
    """Return the Function ``(params, Y, U, m1, P1) -> L`` of a generic :class:`LGSSM` (SPEC §4).

    ``params`` [n_lgssm, K] from :func:`pack_lgssm` (layout :func:`lgssm_layout`), ``Y``
    [ny, K·N] and ``U`` [nu, K·N] from :func:`pack_sequences`, ``m1`` [nx, 1], ``P1`` [nx, nx].
    Cached per shape.
    """
    check_construction(construction)
    lay = lgssm_layout(nx, ny, nu)
    m, P, ll = ca.SX.sym("m", nx, N), ca.SX.sym("P", nx, nx), ca.SX.sym("ll")
    par, y, u = ca.SX.sym("params_k", lay.size), ca.SX.sym("y_k", ny, N), ca.SX.sym("u_k", nu, N)
    A, B, b = ca.reshape(par[lay.A], nx, nx), ca.reshape(par[lay.B], nx, nu), par[lay.b]
    C, D, d = ca.reshape(par[lay.C], ny, nx), ca.reshape(par[lay.D], ny, nu), par[lay.d]
    Q, R, S = ca.reshape(par[lay.Q], nx, nx), ca.reshape(par[lay.R], ny, ny), ca.reshape(par[lay.S], nx, ny)
    bb = ca.repmat(b, 1, N) + (B @ u if nu else 0)
    dd = ca.repmat(d, 1, N) + (D @ u if nu else 0)
    _, _, mp, Pp, _, _, llk = kf_step_sx(m, P, y, A, bb, C, dd, symmetrise(Q), symmetrise(R), S)
    step = ca.Function("lgssm_kf_step", [m, P, ll, par, y, u], [mp, Pp, ll + llk], {"cse": True})
    SYM = ca.MX if construction == "mx" else ca.SX
    Par, Y, U = SYM.sym("params", lay.size, K), SYM.sym("Y", ny, K * N), SYM.sym("U", nu, K * N)
    m1, P1 = SYM.sym("m1", nx), SYM.sym("P1", nx, nx)
    L = scan_filter(step, construction, K, ca.repmat(m1, 1, N), P1, Par, Y, U)
    return ca.Function("lgssm_loglik", [Par, Y, U, m1, P1], [L], ["params", "Y", "U", "m1", "P1"], ["L"])
