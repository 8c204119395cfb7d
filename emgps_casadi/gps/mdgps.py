"""GPS:MD — mirror-descent GPS's C-step (Montgomery & Levine 2016; GPS's ``algorithm_mdgps``, SPEC §8).

KL-constrained LQR on the fitted model against the global policy's linearisation ``π̄``
(:func:`~emgps_casadi.trajopt.kl_lqr.kl_lqr`), with the total bound ``ε = kl_step · step_mult · K``.
Before the C-steps of an iteration, :func:`adjust_steps` sets every condition's ``step_mult`` by
the ``laplace`` rule from the improvements averaged over the conditions, one factor for all, as
GPS's ``_stepadjust`` (:func:`~.step_rules.laplace_step_multipliers`, SPEC §8).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from ..errors import UsageError
from ..rollouts import Trajectories
from ..costs import local_quadratic
from ..trajopt.kl_lqr import kl_lqr
from .settings import GPSSettings
from .state import ConditionState, model_dynamics
from .step_rules import laplace_improvements, laplace_step_multipliers

MODEL_BASED = True
ON_POLICY = False
NEEDS_LINEARIZATION = True
SHARED_STEP_RULE = True


def initial_state(controller, K: int) -> ConditionState:
    return ConditionState(controller, np.array(1.0), np.array(1.0))


def adjust_steps(states: list[ConditionState], models, linearizations, costs,
                 settings: GPSSettings) -> tuple[list[ConditionState], list[dict]]:
    """Return the conditions' states with their next ``step_mult``, and what the rule saw per condition.

    ``costs`` is the task's cost, or one per condition (where targets differ).

    Nothing changes before the first C-step (no ``previous``). Each condition's info holds its
    own predicted and actual improvements, their averages over the conditions and the one factor
    they gave.
    """
    have = [st.previous is not None for st in states]
    if not any(have):
        return list(states), [{} for _ in states]
    if not all(have):
        raise UsageError("adjust_steps: every condition needs its previous C-step, but "
                         f"conditions {[j for j, h in enumerate(have) if not h]} have none")
    costs = list(costs) if isinstance(costs, (list, tuple)) else [costs] * len(states)
    pairs = [laplace_improvements(cost, st.previous, lin, model)
             for st, model, lin, cost in zip(states, models, linearizations, costs)]
    predicted, actual = (np.array(v) for v in zip(*pairs))
    step = laplace_step_multipliers(predicted, actual, [float(st.step_mult) for st in states],
                                    settings.min_step_mult, settings.max_step_mult)
    new = [dataclasses.replace(st, step_mult=np.array(m)) for st, m in zip(states, step.multipliers)]
    infos = [{"predicted_improvement": float(p), "actual_improvement": float(a),
              "mean_predicted_improvement": step.predicted, "mean_actual_improvement": step.actual,
              "step_factor": step.factor} for p, a in zip(predicted, actual)]
    return new, infos


def c_step(state: ConditionState, samples: Trajectories, settings: GPSSettings, model, linearization, cost,
           **_) -> tuple[ConditionState, dict]:
    """Return the next state and what the step did (bound, KL, η, multiplier).

    The multiplier is ``state.step_mult`` as :func:`adjust_steps` left it.
    """
    K = samples.K
    A, B, c, W, m1, P1 = model_dynamics(model)
    mult = float(state.step_mult)
    eps = settings.kl_step * mult * K
    cost = local_quadratic(cost, model, state.controller, m1)  # a cost that is not quadratic: its expansion (SPEC §12)
    res = kl_lqr(A, B, c, W, cost, m1, P1, prev=linearization, epsilon=eps, eta0=float(state.eta))
    info = {"kl_bound": eps, "kl": float(res.kl), "eta": float(res.eta), "step_mult": mult, "status": res.status,
            "search_iterations": res.iterations}
    previous = {"model": model, "linearization": linearization, "controller": res.controller}
    return ConditionState(res.controller, np.array(mult), np.array(float(res.eta)), previous), info
