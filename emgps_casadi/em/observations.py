"""What the E-step conditions on: the observation modes of SPEC §6.

Each mode turns the fitted model and the data into an :class:`ObservationProblem`: the model
the smoother runs on and the sequences ``Y`` it conditions on.

- ``target``: every ``y_k`` is the cost channel's value at zero cost (inference as control).
- ``data``: the rollouts' own cost channel (maximum-likelihood identification of θ).
- ``simulated``: one sequence drawn from the fitted model under the current θ (the authors'
  scripts); it is redrawn every iteration.
- ``quadratic``: exact Gaussian pseudo-observations of the cost: ``exp(-(λ-1) Y_k)`` is the
  likelihood of observing ``L_x x*`` from ``L_x x_k + n`` and ``L_u u*`` from ``L_u u_k + n'``,
  ``n, n' ~ N(0, I / (2(λ-1)))``, with ``Q_x = L_xᵀ L_x``, ``Q_u = L_uᵀ L_u``
  (soc-em-math-notes G2). The cost row of the fitted model is replaced by these channels.
  A cost that is not quadratic gives them through its local expansion
  ``½ yᵀ C_k y + c_kᵀ y`` (SPEC §12): ``½ C_k = L_kᵀ L_k`` and the observed value
  ``z_k = −½ (L_kᵀ)⁺ c_k``, so ``‖L_k y − z_k‖²`` is the expansion up to a constant.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from ..costs import QuadraticCost, QuadraticExpansion, check_cost_channel
from ..numerics import sample_gaussian, symmetrise
from ..inference import LGSSM, TVLGModel, closed_loop
from ..errors import UsageError, finite_array



class ObservationProblem(NamedTuple):
    """The model the E-step runs on and what it conditions on."""

    model: TVLGModel
    y: np.ndarray
    """[N, K, ny] observation sequences."""
    resample: bool
    """Whether ``y`` is redrawn from the model every iteration (``simulated``)."""


def zero_cost_value(cost_channel: str) -> float:
    """Return the cost channel's value at ``Y = 0``: ``-β·0 = 0`` (linear) or ``exp(0) = 1``."""
    return 0.0 if check_cost_channel(cost_channel) == "linear" else 1.0


def pseudo_observations(expansion: QuadraticExpansion, nx: int, tol: float = 1e-12):
    """Return ``(L [K, rows, n], z [K, rows], dropped [K])``: ``‖L_k y − z_k‖² = ½ yᵀ C_k y + c_kᵀ y + const``.

    ``½ C_k = L_kᵀ L_k`` from its eigendecomposition, padded with zero rows to ``expansion.rows``;
    directions of ``C_k`` below ``tol`` (relative) are dropped, and so is the part of ``c_k``
    outside the range of ``C_k`` (zero for a Gauss–Newton or fixed quadratic cost), reported as
    ``dropped``, its norm relative to ``‖c_k‖``.
    """
    K, n = expansion.c.shape
    rows = int(expansion.rows)
    L = np.zeros((K, rows, n))
    z = np.zeros((K, rows))
    dropped = np.zeros(K)
    for k in range(K):
        w, V = np.linalg.eigh(symmetrise(0.5 * expansion.C[k]))
        keep = w > tol * max(1.0, w.max())
        r = int(keep.sum())
        if r > rows:
            raise UsageError(f"the cost's expansion has rank {r} at step {k + 1}, more than its {rows} rows")
        Vk, sw = V[:, keep], np.sqrt(w[keep])
        L[k, :r] = sw[:, None] * Vk.T
        proj = Vk.T @ expansion.c[k]
        z[k, :r] = -0.5 * proj / sw
        norm = np.linalg.norm(expansion.c[k])
        dropped[k] = np.linalg.norm(expansion.c[k] - Vk @ proj) / norm if norm > 0 else 0.0
    return L, z, dropped


def as_expansion(cost, K: int) -> QuadraticExpansion:
    """Return ``cost`` as a :class:`QuadraticExpansion`: an expansion as it is, a :class:`QuadraticCost` exactly.

    A cost that is not quadratic has no expansion without a trajectory: use
    :func:`emgps_casadi.costs.expand_along`.
    """
    if isinstance(cost, QuadraticExpansion):
        if cost.c.shape[0] != K:
            raise UsageError(f"the cost's expansion has {cost.c.shape[0]} steps, the model {K}")
        return cost
    if isinstance(cost, QuadraticCost):
        nx, nu = cost.nx, cost.nu
        return cost.expand(np.zeros((K + 1, nx)), np.zeros((K, nu)))[0]
    raise UsageError(f"cost: expected a QuadraticCost or its expansion along a trajectory "
                     f"(emgps_casadi.costs.expand_along), got {type(cost).__name__}")


def quadratic_pseudo_model(model: TVLGModel, cost, cost_weight: float) -> tuple[TVLGModel, np.ndarray]:
    """Return the model with the cost row replaced by pseudo-observations, and their values [K, ny].

    ``cost`` is a :class:`QuadraticCost` or a :class:`QuadraticExpansion` (SPEC §12). The new
    outputs are ``L_k [x_k; u_k]`` with noise ``I / (2 cost_weight)`` independent of the
    dynamics noise; observing ``z_k`` multiplies the likelihood by ``exp(-cost_weight · ℓ_k)``
    up to a constant, exactly for a quadratic cost.
    """
    if cost_weight <= 0:
        raise UsageError(f"cost_weight must be positive, got {cost_weight}")
    K, nx = model.K, model.nx
    L, z, _ = pseudo_observations(as_expansion(cost, K), nx)
    ny = L.shape[1]
    Sigma_P = np.zeros((K, nx + ny, nx + ny))
    Sigma_P[:, :nx, :nx] = model.Sigma_P[:, :nx, :nx]
    Sigma_P[:, nx:, nx:] = np.eye(ny) / (2.0 * cost_weight)
    pseudo = TVLGModel(
        Ad=model.Ad, Bd=model.Bd, Ay=L[:, :, :nx].copy(), By=L[:, :, nx:].copy(), cd=model.cd, cy=np.zeros((K, ny)),
        Sigma_P=Sigma_P, x1_mean=model.x1_mean, x1_cov=model.x1_cov, measurement_variance=model.measurement_variance,
    )
    return pseudo, z


def sample_lgssm(lgssm: LGSSM, m1: np.ndarray, P1: np.ndarray, rng: np.random.Generator, n: int = 1) -> np.ndarray:
    """Return ``n`` output sequences [n, K, ny] drawn from ``lgssm`` with ``x_1 ~ N(m1, P1)``."""
    K, nx, ny = lgssm.K, lgssm.nx, lgssm.ny
    out = np.empty((n, K, ny))

    x = sample_gaussian(m1, P1, rng, n)
    for k in range(K):
        Pi = np.block([[lgssm.Q[k], lgssm.S[k]], [lgssm.S[k].T, lgssm.R[k]]])
        noise = sample_gaussian(np.zeros(len(Pi)), Pi, rng, n)
        out[:, k] = x @ lgssm.C[k].T + lgssm.d[k] + noise[:, nx:]
        x = x @ lgssm.A[k].T + lgssm.b[k] + noise[:, :nx]
    return out


def make_observations(
    mode: str,
    model: TVLGModel,
    cost,
    y_data=None,
    cost_channel: str = "linear",
    cost_weight: float = 1.0,
) -> ObservationProblem:
    """Return the :class:`ObservationProblem` of ``mode`` (SPEC §6) on a fitted ``model``.

    Parameters
    ----------
    mode : "quadratic" | "target" | "data" | "simulated"
    model : TVLGModel with the cost channel as its output row (``ny = 1``)
    cost : QuadraticCost, or a cost's :class:`QuadraticExpansion` along the trajectory (used by ``quadratic``)
    y_data : array [N, K, ny] or [K, ny], the rollouts' cost channel (required by ``data``)
    cost_channel : the transform the model's output row carries (``target`` needs its zero-cost value)
    cost_weight : ``λ - 1`` of ``quadratic``
    """
    K, ny = model.K, model.ny
    if mode == "quadratic":
        pseudo, targets = quadratic_pseudo_model(model, cost, cost_weight)
        return ObservationProblem(pseudo, targets[None], False)
    if mode == "target":
        return ObservationProblem(model, np.full((1, K, ny), zero_cost_value(cost_channel)), False)
    if mode == "data":
        if y_data is None:
            raise UsageError("mode 'data' needs the rollouts' cost channel y_data [N, K, ny]")
        y = finite_array("y_data", y_data)
        y = y[None] if y.ndim == 2 else y
        if y.ndim != 3 or y.shape[1:] != (K, ny):
            raise UsageError(f"y_data must have shape (N, K, ny) = (N, {K}, {ny}), got {np.shape(y_data)}")
        return ObservationProblem(model, y, False)
    if mode == "simulated":
        return ObservationProblem(model, np.zeros((1, K, ny)), True)
    raise UsageError(f"mode: unknown value {mode!r} (choose from quadratic, target, data, simulated)")


def resample(problem: ObservationProblem, controller, rng: np.random.Generator, m1, P1) -> ObservationProblem:
    """Return the problem with ``y`` redrawn from its model under ``controller`` (``simulated``)."""
    y = sample_lgssm(closed_loop(problem.model, controller), m1, P1, rng, n=problem.y.shape[0])
    return problem._replace(y=y)
