"""The KL step-size rules of the GPS baselines (SPEC §8; GPS's ``_stepadjust``, gps-codebase-notes §3).

- ``laplace`` (MD-GPS): the multiplier follows the ratio of the predicted to the actual improvement
  of the expected cost (:func:`~emgps_casadi.trajopt.kl_lqr.step_multiplier`), each expected cost
  a Laplace (moment-propagation) estimate under a fitted model. With several conditions the
  improvements are averaged over them and every condition's multiplier gets the same factor, as
  GPS's ``algorithm_mdgps._stepadjust`` (SPEC §8): one condition's noisy estimate does not decide
  its step alone, and the conditions, which share one global policy, move at one pace.
- ``res_percent`` (PILQR): per step, the share of the cost-to-go that the fitted model and the
  cost model do not explain decides: the bound doubles where the model explains nearly all of
  it and halves where it explains too little.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from ..em.cost_to_go import predicted_cost_to_go
from ..errors import UsageError
from ..trajopt.kl_lqr import step_multiplier


def linear_schedule(first_last, K: int) -> np.ndarray:
    """Return ``np.linspace(first, last, K)``: a per-step setting given by its ends (GPS's PILQR defaults)."""
    first, last = first_last
    return np.linspace(float(first), float(last), K)


def residual_step_multipliers(residual, costs, multiplier, low, high, increase: float = 0.05,
                              decrease: float = 0.2) -> np.ndarray:
    """Return the next per-step KL multipliers of PILQR's ``res_percent`` rule.

    Parameters
    ----------
    residual : [N, K] the rollouts' costs minus their replay through the model (:func:`~.pilqr.replayed_costs`)
    costs : [N, K] the rollouts' costs
    multiplier, low, high : [K] the current multipliers and their bounds
    increase, decrease : the ratios below which the bound doubles and above which it halves
    """
    R, Y = np.abs(np.asarray(residual, float)), np.abs(np.asarray(costs, float))
    res = np.cumsum(R[:, ::-1], axis=1)[:, ::-1].mean(axis=0)
    act = np.cumsum(Y[:, ::-1], axis=1)[:, ::-1].mean(axis=0)
    ratio = res / np.maximum(act, 1e-300)
    factor = np.where(ratio > decrease, 0.5, np.where(ratio < increase, 2.0, 1.0))
    return np.clip(factor * np.asarray(multiplier, float), low, high)


def laplace_improvements(cost, previous: dict, linearization, model) -> tuple[float, float]:
    """Return ``(predicted, actual)``: one condition's improvements of the ``laplace`` rule.

    ``previous`` holds the last iteration's ``model``, policy ``linearization`` and C-step
    ``controller``. Predicted improvement: ``L(π̄_prev; dyn_prev) − L(p_new; dyn_prev)``; actual:
    ``L(π̄_prev; dyn_prev) − L(π̄_cur; dyn_cur)``: how much of what the C-step promised the global
    policy delivered (``L`` the Laplace estimate of the expected total cost, GPS's
    ``estimate_cost``). With a noise-aware model (``measurement_variance`` ϖ > 0) ``L`` also counts
    the action noise ``F diag(ϖ) Fᵀ`` that a controller acting on measured states adds; GPS's
    models have no ϖ, and the GPS-style fit (``identification="gps"``) sets it to 0, so there the
    estimate is GPS's.
    """
    base = predicted_cost_to_go(previous["model"], previous["linearization"], cost)
    predicted = base - predicted_cost_to_go(previous["model"], previous["controller"], cost)
    actual = base - predicted_cost_to_go(model, linearization, cost)
    return float(predicted), float(actual)


class LaplaceStep(NamedTuple):
    """What the ``laplace`` rule decided for all conditions together."""

    multipliers: np.ndarray
    """[C] the next multipliers, each ``clip(factor · multiplier_c, low, high)``."""
    factor: float
    """The one factor ``clip(p / (2 max(1e-4, p − a)), 0.1, 5)`` of the averaged improvements."""
    predicted: float
    """``p``: the predicted improvement averaged over the conditions."""
    actual: float
    """``a``: the actual improvement averaged over the conditions."""


def laplace_step_multipliers(predicted, actual, multipliers, low: float, high: float) -> LaplaceStep:
    """Return the next multipliers of the ``laplace`` rule from the conditions' improvements.

    Parameters
    ----------
    predicted, actual : [C] each condition's improvements (:func:`laplace_improvements`)
    multipliers : [C] the current multipliers
    low, high : the bounds of the multipliers (``min_step_mult``, ``max_step_mult``)

    The improvements are averaged over the conditions (GPS averages the three Laplace costs they
    are differences of, which is the same) and one factor applies to every condition (SPEC §8).
    """
    p, a, m = (np.atleast_1d(np.asarray(v, float)) for v in (predicted, actual, multipliers))
    if not (p.ndim == 1 and p.shape == a.shape == m.shape and p.size > 0):
        raise UsageError(f"predicted, actual and multipliers must be one value per condition, got shapes "
                         f"{p.shape}, {a.shape}, {m.shape}")
    mean_p, mean_a = float(p.mean()), float(a.mean())
    factor = step_multiplier(mean_p, mean_a, 1.0, 0.0, np.inf)
    new = np.array([step_multiplier(mean_p, mean_a, float(v), low, high) for v in m])
    return LaplaceStep(new, factor, mean_p, mean_a)
