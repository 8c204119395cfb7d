"""GPS:MD — mirror-descent GPS's C-step (Montgomery & Levine 2016; GPS's ``algorithm_mdgps``, SPEC §8).

KL-constrained LQR on the fitted model against the global policy's linearisation ``π̄``
(:func:`~emgps_casadi.trajopt.kl_lqr.kl_lqr`), with the total bound ``ε = kl_step · step_mult · K``
and the ``laplace`` step rule shared with GPS (:func:`~.step_rules.laplace_step_multiplier`).
"""

from __future__ import annotations

import numpy as np

from ..rollouts import Trajectories
from ..trajopt.kl_lqr import kl_lqr
from .settings import GPSSettings
from .state import ConditionState, model_dynamics
from .step_rules import laplace_step_multiplier

MODEL_BASED = True
ON_POLICY = False
NEEDS_LINEARIZATION = True


def initial_state(controller, K: int) -> ConditionState:
    return ConditionState(controller, np.array(1.0), np.array(1.0))


def c_step(state: ConditionState, samples: Trajectories, settings: GPSSettings, model, linearization, cost,
           **_) -> tuple[ConditionState, dict]:
    """Return the next state and what the step did (bound, KL, η, multiplier, predicted and actual gains)."""
    K = samples.K
    A, B, c, W, m1, P1 = model_dynamics(model)
    mult = float(state.step_mult)
    info = {}
    if state.previous is not None:
        mult, predicted, actual = laplace_step_multiplier(cost, state.previous, linearization, model, mult,
                                                          settings.min_step_mult, settings.max_step_mult)
        info.update(predicted_improvement=predicted, actual_improvement=actual)
    eps = settings.kl_step * mult * K
    res = kl_lqr(A, B, c, W, cost, m1, P1, prev=linearization, epsilon=eps, eta0=float(state.eta))
    info.update(kl_bound=eps, kl=float(res.kl), eta=float(res.eta), step_mult=mult, status=res.status,
                search_iterations=res.iterations)
    previous = {"model": model, "linearization": linearization, "controller": res.controller}
    return ConditionState(res.controller, np.array(mult), np.array(float(res.eta)), previous), info
