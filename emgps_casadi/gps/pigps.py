"""GPS:PI — PI²-GPS's C-step (Chebotar et al. 2017; GPS's ``algorithm_pigps``, SPEC §8).

Model-free: PI² re-weights the feed-forward actions of the iteration's samples by their
costs-to-go (:func:`~emgps_casadi.trajopt.pi2.pi2_update`). From iteration 1 the samples are
the global policy's (on-policy, GPS's ``sample_on_policy``); the feedback gains of the local
controller are kept (zero from the drift or zero start, so the local controller is open loop).
"""

from __future__ import annotations

import numpy as np

from ..rollouts import Trajectories
from ..trajopt.pi2 import pi2_update
from .settings import GPSSettings
from .state import ConditionState

MODEL_BASED = False
ON_POLICY = True
NEEDS_LINEARIZATION = False
SHARED_STEP_RULE = False  # PI² has no step multiplier


def initial_state(controller, K: int) -> ConditionState:
    return ConditionState(controller, np.array(1.0), np.array(1.0))


def c_step(state: ConditionState, samples: Trajectories, settings: GPSSettings, **_) -> tuple[ConditionState, dict]:
    """Return the next state and what the step did (temperatures, effective sample sizes)."""
    K = samples.K
    res = pi2_update(state.controller, samples.observations[:, :K], samples.actions, samples.costs,
                     epsilon=settings.pi2_kl_threshold, covariance_damping=settings.covariance_damping,
                     eta_min=settings.min_temperature)
    info = {"kl_bound": settings.pi2_kl_threshold, "eta": res.temperatures.tolist(),
            "effective_samples_min": float(res.effective_samples.min()), "status": "pi2"}
    return ConditionState(res.controller, state.step_mult, res.temperatures), info
