"""The KL step-size rules of the GPS baselines (SPEC §8; GPS's ``_stepadjust``, gps-codebase-notes §3).

- ``laplace`` (MD-GPS): the multiplier follows the ratio of the predicted to the actual improvement
  of the expected cost (:func:`~emgps_casadi.trajopt.kl_lqr.step_multiplier`), each expected cost
  a Laplace (moment-propagation) estimate under a fitted model.
- ``res_percent`` (PILQR): per step, the share of the cost-to-go that the fitted model and the
  cost model do not explain decides: the bound doubles where the model explains nearly all of
  it and halves where it explains too little.
"""

from __future__ import annotations

import numpy as np

from ..em.cost_to_go import predicted_cost_to_go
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


def laplace_step_multiplier(cost, previous: dict, linearization, model, multiplier: float, low: float,
                            high: float) -> tuple[float, float, float]:
    """Return ``(multiplier, predicted, actual)`` of MD-GPS's ``laplace`` rule.

    ``previous`` holds the last iteration's ``model``, policy ``linearization`` and C-step
    ``controller``. Predicted improvement: ``L(π̄_prev; dyn_prev) − L(p_new; dyn_prev)``; actual:
    ``L(π̄_prev; dyn_prev) − L(π̄_cur; dyn_cur)``: how much of what the C-step promised the global
    policy delivered.
    """
    base = predicted_cost_to_go(previous["model"], previous["linearization"], cost)
    predicted = base - predicted_cost_to_go(previous["model"], previous["controller"], cost)
    actual = base - predicted_cost_to_go(model, linearization, cost)
    return step_multiplier(predicted, actual, multiplier, low, high), predicted, actual
