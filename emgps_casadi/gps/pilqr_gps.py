"""GPS:iLQG — PILQR-GPS's C-step (Chebotar et al. 2017; GPS's ``algorithm_mdgps_pilqr``, SPEC §8).

Per-step KL-constrained LQR on the fitted model against the global policy's linearisation,
then PI² on the residual cost of the local controller's samples
(:func:`~emgps_casadi.trajopt.pilqr.pilqr_update`). The per-step bounds
``ε_k = kl_step_k · step_mult_k`` follow the ``res_percent`` rule
(:func:`~.step_rules.residual_step_multipliers`), measured on this iteration's samples replayed
through this iteration's model from its mean initial state ``x1_mean`` (GPS's
``approximated_cost`` starts from ``x0mu``, SPEC §8).
"""

from __future__ import annotations

import numpy as np

from ..rollouts import Trajectories
from ..costs import local_quadratic
from ..trajopt.pilqr import pilqr_update, replayed_costs
from .settings import GPSSettings
from .state import ConditionState, model_dynamics
from .step_rules import linear_schedule, residual_step_multipliers

MODEL_BASED = True
ON_POLICY = False
NEEDS_LINEARIZATION = True
SHARED_STEP_RULE = False  # res_percent adapts per condition, in c_step, as GPS's PILQR


def initial_state(controller, K: int) -> ConditionState:
    return ConditionState(controller, np.ones(K), np.ones(K))


def c_step(state: ConditionState, samples: Trajectories, settings: GPSSettings, model, linearization, cost,
           iteration: int, **_) -> tuple[ConditionState, dict]:
    """Return the next state and what the step did (bounds, KL, η, multipliers, residual share)."""
    K = samples.K
    A, B, c, W, m1, P1 = model_dynamics(model)
    X, U, Y = samples.observations, samples.actions, samples.costs
    mult = np.asarray(state.step_mult, float)
    cost = local_quadratic(cost, model, state.controller, m1)  # a cost that is not quadratic: its expansion (SPEC §12)
    residual = Y - replayed_costs(A, B, c, state.controller, X, U, cost, m1)  # from the mean x₀, as GPS
    if iteration > 0:  # GPS adjusts from the second iteration on
        mult = residual_step_multipliers(residual, Y, mult, linear_schedule(settings.pilqr_min_step_mult, K),
                                         linear_schedule(settings.pilqr_max_step_mult, K),
                                         settings.residual_ratio_increase, settings.residual_ratio_decrease)
    eps = linear_schedule(settings.pilqr_kl_step, K) * mult
    res = pilqr_update(A, B, c, W, cost, state.controller, X, U, Y, eps, m1, P1,
                       covariance_damping=settings.covariance_damping, eta_min=settings.min_temperature,
                       kl_reference=linearization, eta0=state.eta, pi2_epsilon=settings.pilqr_pi2_kl_threshold,
                       residual=residual)
    info = {"kl_bound": float(eps.sum()), "kl": float(np.sum(res.lqr.kl)), "eta": np.asarray(res.lqr.eta).tolist(),
            "step_mult": mult.tolist(), "status": res.lqr.status,
            "residual_share": float(np.abs(residual).sum() / max(np.abs(Y).sum(), 1e-300))}
    return ConditionState(res.controller, mult, np.asarray(res.lqr.eta)), info
