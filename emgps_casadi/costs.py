"""Costs: the quadratic tracking cost, the local quadratic expansion every cost gives, and the
names of the cost channel (SPEC §1, §6, §12).

Every cost of the task protocol gives ``stage_costs(states, actions)`` (per step, the final
term ``ℓ_K(x_{K+1})`` counted in the last step) and ``expand(X̄, Ū)``, its second-order
expansion around a mean trajectory (:class:`QuadraticExpansion`); :func:`expand_along` folds
the final term into the last step through a model's last transition, so the learners see
``K`` quadratic step costs in ``y = [x; u]``. :class:`QuadraticCost` is exact and the same at
every point; :class:`emgps_casadi.casadi_cost.CasadiCost` takes any CasADi cost.

The cost channel is what the dynamics fit models as its output row: ``"linear"``,
``y = -β·Y``, or ``"exp"``, the paper's ``y = exp(-β·Y)`` (eq. 4). The channel and its scale
β are settings of the dynamics fit (``DynamicsSettings.cost_channel``, ``cost_scale``), the
one place β lives; :data:`COST_CHANNELS` is the vocabulary every layer checks against.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from .errors import UsageError, check_positive, finite_array

COST_CHANNELS = ("linear", "exp")
"""Transforms ``y = h(Y)`` of the cost channel: ``-β·Y`` or ``exp(-β·Y)`` (SPEC §1)."""


def check_cost_channel(channel: str) -> str:
    """Return ``channel`` if it names a cost channel; raise ``ValueError`` naming the choices otherwise."""
    if channel not in COST_CHANNELS:
        raise UsageError(f"cost_channel: unknown value {channel!r} (choose from {', '.join(COST_CHANNELS)})")
    return channel


def check_psd(name: str, M: np.ndarray, strict: bool) -> np.ndarray:
    """Return ``M`` as a float array after checking it is square, symmetric and PSD (PD if strict)."""
    M = finite_array(name, M, ndim=2)
    if M.shape[0] != M.shape[1]:
        raise UsageError(f"{name} must be a square matrix, got shape {M.shape}")
    if not np.allclose(M, M.T, rtol=1e-10, atol=1e-12):
        raise UsageError(f"{name} must be symmetric")
    eig = np.linalg.eigvalsh(M)
    if strict and eig.min() <= 0:
        raise UsageError(f"{name} must be positive definite (smallest eigenvalue {eig.min():g})")
    if not strict and eig.min() < -1e-12 * max(1.0, abs(eig).max()):
        raise UsageError(f"{name} must be positive semidefinite (smallest eigenvalue {eig.min():g})")
    return M


class QuadraticExpansion(NamedTuple):
    """``ℓ_k(y) ≈ ½ yᵀ C_k y + c_kᵀ y + const_k`` in absolute coordinates ``y = [x_k; u_k]``, k = 1..K.

    ``rows`` is how many pseudo-observation rows EM's quadratic mode gives it (SPEC §6): the
    rank of a fixed cost, ``nx + nu`` for one that changes from point to point (so the M-step's
    graphs keep one shape).
    """

    C: np.ndarray
    """[K, n, n] symmetric."""
    c: np.ndarray
    """[K, n]."""
    const: np.ndarray
    """[K]."""
    rows: int

    def step_value(self, k: int, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Return the expansion of step ``k`` at states ``x [..., nx]`` and actions ``u [..., nu]``."""
        y = np.concatenate([np.asarray(x, float), np.asarray(u, float)], axis=-1)
        return 0.5 * np.einsum("...i,ij,...j->...", y, self.C[k], y) + y @ self.c[k] + self.const[k]

    def expected(self, mean: np.ndarray, cov: np.ndarray) -> np.ndarray:
        """Return ``E[ℓ_k]`` [K] for ``y_k ~ (mean [K, n], cov [K, n, n])``: ``½ tr C(Σ + μμᵀ) + cᵀμ + const``."""
        second = cov + np.einsum("ki,kj->kij", mean, mean)
        return 0.5 * np.einsum("kij,kji->k", self.C, second) + np.einsum("ki,ki->k", self.c, mean) + self.const


class TestedAction(NamedTuple):
    """The action a success test looks at: ``u = actions[:, step]`` passes when ``(u − c)ᵀ W (u − c) ≤ 1``.

    What EM's optional tested-action penalty (:attr:`~emgps_casadi.em.EMSettings.tested_action_weight`)
    adds to the cost, in the ellipse's own units.
    """

    __test__ = False  # not a pytest class
    step: int
    """0-based index into ``actions`` (``K − 2`` for the paper's ``u_{K−1}``)."""
    center: np.ndarray
    """[nu] the ellipse's centre ``c``."""
    metric: np.ndarray
    """[nu, nu] ``W``, symmetric positive definite (``diag(radii⁻²)`` for an axis-aligned ellipse)."""


class TestedActionPenalty:
    """A cost plus ``w · (u_s − c)ᵀ W (u_s − c)`` on the action a success test looks at (SPEC §10 [departure]).

    The paper's test passes a rollout only if the tested action lies in an ellipse; at the
    noise-aware optimum its spread comes mostly from one gain that costs almost nothing to change
    (``docs/success_ridge.md``). This asks for the test: the penalty is the action's distance from
    the ellipse's centre in the ellipse's own units, so ``w`` is the cost of reaching its edge. It
    is a cost like any other: its expansion is the wrapped cost's plus the exact quadratic term.
    """

    __test__ = False  # not a pytest class

    def __init__(self, cost, tested: TestedAction, weight: float):
        check_positive("tested_action_weight", weight)
        self.cost, self.tested, self.weight = cost, tested, float(weight)
        self.center = finite_array("tested action center", tested.center, shape=(cost.nu,))
        self.metric = finite_array("tested action metric", tested.metric, shape=(cost.nu, cost.nu))

    @property
    def nx(self) -> int:
        return self.cost.nx

    @property
    def nu(self) -> int:
        return self.cost.nu

    def _penalty(self, actions: np.ndarray) -> np.ndarray:
        du = np.asarray(actions, dtype=float)[..., self.tested.step, :] - self.center
        return self.weight * np.einsum("...i,ij,...j->...", du, self.metric, du)

    def stage_costs(self, states: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """Return the wrapped cost's per-step costs with the penalty at the tested step."""
        out = np.array(self.cost.stage_costs(states, actions), dtype=float)
        out[..., self.tested.step] += self._penalty(actions)
        return out

    def expand(self, states: np.ndarray, actions: np.ndarray):
        """Return the wrapped cost's expansion with the penalty's exact quadratic term added, and its final term."""
        running, final = self.cost.expand(states, actions)
        C, c, const = running.C.copy(), running.c.copy(), running.const.copy()
        k, nx, W = self.tested.step, self.nx, self.weight * self.metric
        # ℓ = ½ yᵀ C y + cᵀ y + const, so w (u − m)ᵀ W (u − m) adds 2wW, −2wW m and w mᵀ W m
        C[k, nx:, nx:] += 2.0 * W
        c[k, nx:] -= 2.0 * W @ self.center
        const[k] += float(self.center @ W @ self.center)
        rows = max(running.rows, int(np.linalg.matrix_rank(C[k])))
        return QuadraticExpansion(C, c, const, rows), final


def with_tested_action_penalty(cost, tested: TestedAction | None, weight: float):
    """Return ``cost`` with :class:`TestedActionPenalty` of ``weight`` (``cost`` itself when ``weight`` is 0)."""
    if weight == 0:
        return cost
    if tested is None:
        raise UsageError("tested_action_weight: the task's success test names no tested action to penalise")
    if isinstance(cost, QuadraticExpansion):
        raise UsageError("tested_action_weight: penalise the cost, not an expansion of it")
    return TestedActionPenalty(cost, tested, weight)


def fold_final(running: QuadraticExpansion, final, A: np.ndarray, B: np.ndarray, c: np.ndarray,
               process_cov: np.ndarray | None = None) -> QuadraticExpansion:
    """Return ``running`` with the final term ``½ x'ᵀ C_f x' + c_fᵀ x' + k_f`` folded into its last step.

    ``x' = A x + B u + c + w`` is the last transition (``w ~ N(0, process_cov)``): with ``G = [A B]``
    the term is ``½ yᵀ Gᵀ C_f G y + (Gᵀ(C_f c + c_f))ᵀ y`` plus a constant, its expectation over ``w``
    exactly. ``final`` is ``(C_f, c_f, k_f)`` or ``None`` (nothing to fold).
    """
    if final is None:
        return running
    Cf, cf, kf = (np.asarray(v, dtype=float) for v in final)
    G = np.hstack([A, B])
    C, cv, k = running.C.copy(), running.c.copy(), running.const.copy()
    C[-1] += G.T @ Cf @ G
    cv[-1] += G.T @ (Cf @ c + cf)
    k[-1] += 0.5 * c @ Cf @ c + cf @ c + float(kf)
    if process_cov is not None:
        k[-1] += 0.5 * float(np.trace(Cf @ process_cov))
    C[-1] = 0.5 * (C[-1] + C[-1].T)
    return QuadraticExpansion(C, cv, k, running.rows)


def mean_trajectory(A, B, c, F, e, m1) -> tuple[np.ndarray, np.ndarray]:
    """Return the mean states ``X̄ [K+1, nx]`` and actions ``Ū [K, nu]`` of ``u = F x + e`` on ``x' = A x + B u + c``.

    The measurement noise has zero mean, so it leaves the means as they are.
    """
    K = len(A)
    X = np.empty((K + 1, len(m1)))
    U = np.empty((K, F.shape[1]))
    X[0] = m1
    for k in range(K):
        U[k] = F[k] @ X[k] + e[k]
        X[k + 1] = A[k] @ X[k] + B[k] @ U[k] + c[k]
    return X, U


def expand_along(cost, model, controller, m1=None) -> QuadraticExpansion:
    """Return ``cost``'s expansion along the mean trajectory of ``controller`` on ``model``, its final term folded (SPEC §12).

    ``model`` is a fitted :class:`~emgps_casadi.inference.TVLGModel` (``Ad, Bd, cd``, the process
    noise in ``Sigma_P``); for a :class:`QuadraticCost` this is its exact expansion at any point.
    """
    m1 = np.asarray(model.x1_mean if m1 is None else m1, dtype=float)
    X, U = mean_trajectory(model.Ad, model.Bd, model.cd, controller.F, controller.e, m1)
    running, final = cost.expand(X, U)
    nx = model.nx
    return fold_final(running, final, model.Ad[-1], model.Bd[-1], model.cd[-1], model.Sigma_P[-1, :nx, :nx])


def local_quadratic(cost, model, controller, m1=None):
    """Return ``cost`` as the learners' quadratic model of it: a :class:`QuadraticCost` as it is, any
    other cost's :func:`expand_along` the controller's mean trajectory on ``model`` (SPEC §12)."""
    if isinstance(cost, (QuadraticCost, QuadraticExpansion)):
        return cost
    return expand_along(cost, model, controller, m1)


@dataclass(frozen=True)
class QuadraticCost:
    """``Y_k = (x-x*)ᵀ Qx (x-x*) + (u-u*)ᵀ Qu (u-u*)``.

    Parameters
    ----------
    Qx : array [nx, nx], symmetric positive semidefinite.
    Qu : array [nu, nu], symmetric positive definite.
    x_target : array [nx]
    u_target : array [nu]
    """

    Qx: np.ndarray
    Qu: np.ndarray
    x_target: np.ndarray
    u_target: np.ndarray

    def __post_init__(self):
        Qx = check_psd("Qx", self.Qx, strict=False)
        Qu = check_psd("Qu", self.Qu, strict=True)
        xt = np.asarray(self.x_target, dtype=float).reshape(-1)
        ut = np.asarray(self.u_target, dtype=float).reshape(-1)
        if xt.shape != (Qx.shape[0],):
            raise UsageError(f"x_target must have shape ({Qx.shape[0]},) to match Qx, got {xt.shape}")
        if ut.shape != (Qu.shape[0],):
            raise UsageError(f"u_target must have shape ({Qu.shape[0]},) to match Qu, got {ut.shape}")
        for name, arr in (("Qx", Qx), ("Qu", Qu), ("x_target", xt), ("u_target", ut)):
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)

    @property
    def nx(self) -> int:
        return self.Qx.shape[0]

    @property
    def nu(self) -> int:
        return self.Qu.shape[0]

    def state_cost(self, x: np.ndarray) -> np.ndarray:
        """Return ``(x-x*)ᵀ Qx (x-x*)`` over any leading dimensions of ``x``."""
        dx = np.asarray(x, dtype=float) - self.x_target
        return np.einsum("...i,ij,...j->...", dx, self.Qx, dx)

    def action_cost(self, u: np.ndarray) -> np.ndarray:
        """Return ``(u-u*)ᵀ Qu (u-u*)`` over any leading dimensions of ``u``."""
        du = np.asarray(u, dtype=float) - self.u_target
        return np.einsum("...i,ij,...j->...", du, self.Qu, du)

    def value(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Return the quadratic cost ``Y_k`` (broadcast over leading dimensions)."""
        return self.state_cost(x) + self.action_cost(u)

    def step_value(self, k: int, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Return ``Y_k(x, u)`` (the same at every step; the interface of :class:`QuadraticExpansion`)."""
        return self.value(x, u)

    def stage_costs(self, states: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """Return the per-step costs ``[..., K]`` of states ``[..., K+1, nx]`` and actions ``[..., K, nu]`` (no final term)."""
        return self.value(np.asarray(states)[..., :-1, :], actions)

    def expand(self, states: np.ndarray, actions: np.ndarray):
        """Return the exact expansion (:class:`QuadraticExpansion`, the same at every step) and no final term."""
        K = np.shape(actions)[-2]
        Q = np.zeros((self.nx + self.nu,) * 2)
        Q[:self.nx, :self.nx], Q[self.nx:, self.nx:] = self.Qx, self.Qu
        target = np.concatenate([self.x_target, self.u_target])
        rows = int(np.linalg.matrix_rank(self.Qx) + np.linalg.matrix_rank(self.Qu))
        return QuadraticExpansion(np.broadcast_to(2.0 * Q, (K,) + Q.shape).copy(),
                                  np.broadcast_to(-2.0 * Q @ target, (K, len(target))).copy(),
                                  np.full(K, float(target @ Q @ target)), rows), None

    def derivatives(self, x: np.ndarray, u: np.ndarray):
        """Return ``(Y_x, Y_u, Y_xx, Y_uu, Y_ux)`` of ``Y`` at one point ``(x, u)``."""
        x = np.asarray(x, dtype=float)
        u = np.asarray(u, dtype=float)
        return (
            2.0 * self.Qx @ (x - self.x_target),
            2.0 * self.Qu @ (u - self.u_target),
            2.0 * self.Qx,
            2.0 * self.Qu,
            np.zeros((self.nu, self.nx)),
        )
