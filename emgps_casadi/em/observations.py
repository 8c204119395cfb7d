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
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from ..costs import QuadraticCost, check_cost_channel
from ..numerics import sample_gaussian, symmetrise
from ..inference import LGSSM, TVLGModel, closed_loop
from ..errors import UsageError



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


def factor_weight(Q: np.ndarray, tol: float = 1e-12) -> np.ndarray:
    """Return ``L`` [rank, n] with ``Lᵀ L = Q`` for a symmetric PSD ``Q`` (zero directions dropped)."""
    w, V = np.linalg.eigh(symmetrise(Q))
    keep = w > tol * max(1.0, w.max())
    return (np.sqrt(w[keep])[:, None] * V[:, keep].T)


def quadratic_pseudo_model(model: TVLGModel, cost: QuadraticCost, temperature: float) -> tuple[TVLGModel, np.ndarray]:
    """Return the model with the cost row replaced by pseudo-observations, and their values [K, ny].

    The new outputs are ``[L_x x_k; L_u u_k]`` with noise ``I / (2 temperature)`` independent of
    the dynamics noise; observing ``[L_x x*; L_u u*]`` multiplies the likelihood by
    ``exp(-temperature · Y_k)`` exactly.
    """
    if temperature <= 0:
        raise UsageError(f"temperature must be positive, got {temperature}")
    K, nx, nu = model.K, model.nx, model.nu
    Lx, Lu = factor_weight(cost.Qx), factor_weight(cost.Qu)
    rx, ru = Lx.shape[0], Lu.shape[0]
    ny = rx + ru
    Ay = np.zeros((K, ny, nx))
    By = np.zeros((K, ny, nu))
    Ay[:, :rx] = Lx
    By[:, rx:] = Lu
    Sigma_P = np.zeros((K, nx + ny, nx + ny))
    Sigma_P[:, :nx, :nx] = model.Sigma_P[:, :nx, :nx]
    Sigma_P[:, nx:, nx:] = np.eye(ny) / (2.0 * temperature)
    pseudo = TVLGModel(
        Ad=model.Ad, Bd=model.Bd, Ay=Ay, By=By, cd=model.cd, cy=np.zeros((K, ny)), Sigma_P=Sigma_P,
        x1_mean=model.x1_mean, x1_cov=model.x1_cov, measurement_noise=model.measurement_noise,
    )
    targets = np.concatenate([Lx @ cost.x_target, Lu @ cost.u_target])
    return pseudo, np.broadcast_to(targets, (K, ny)).copy()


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
    cost: QuadraticCost,
    y_data=None,
    cost_channel: str = "linear",
    temperature: float = 1.0,
) -> ObservationProblem:
    """Return the :class:`ObservationProblem` of ``mode`` (SPEC §6) on a fitted ``model``.

    Parameters
    ----------
    mode : "quadratic" | "target" | "data" | "simulated"
    model : TVLGModel with the cost channel as its output row (``ny = 1``)
    cost : QuadraticCost (used by ``quadratic``)
    y_data : array [N, K, ny] or [K, ny], the rollouts' cost channel (required by ``data``)
    cost_channel : the transform the model's output row carries (``target`` needs its zero-cost value)
    temperature : ``λ - 1`` of ``quadratic``
    """
    K, ny = model.K, model.ny
    if mode == "quadratic":
        pseudo, targets = quadratic_pseudo_model(model, cost, temperature)
        return ObservationProblem(pseudo, targets[None], False)
    if mode == "target":
        return ObservationProblem(model, np.full((1, K, ny), zero_cost_value(cost_channel)), False)
    if mode == "data":
        if y_data is None:
            raise UsageError("mode 'data' needs the rollouts' cost channel y_data [N, K, ny]")
        y = np.asarray(y_data, dtype=float)
        y = y[None] if y.ndim == 2 else y
        if y.ndim != 3 or y.shape[1:] != (K, ny):
            raise UsageError(f"y_data must have shape (N, K, ny) = (N, {K}, {ny}), got {np.shape(y_data)}")
        if not np.all(np.isfinite(y)):
            n, k = np.argwhere(~np.isfinite(y))[0][:2]
            raise UsageError(f"y_data has a NaN or infinite value in sequence {n} at step {k}")
        return ObservationProblem(model, y, False)
    if mode == "simulated":
        return ObservationProblem(model, np.zeros((1, K, ny)), True)
    raise UsageError(f"mode: unknown value {mode!r} (choose from quadratic, target, data, simulated)")


def resample(problem: ObservationProblem, controller, rng: np.random.Generator, m1, P1) -> ObservationProblem:
    """Return the problem with ``y`` redrawn from its model under ``controller`` (``simulated``)."""
    y = sample_lgssm(closed_loop(problem.model, controller), m1, P1, rng, n=problem.y.shape[0])
    return problem._replace(y=y)
