"""Dynamics fitting: time-varying linear-Gaussian models with a cost channel (SPEC §2).

- :class:`DynamicsSettings` — every option and default, one frozen dataclass;
- :func:`fit_dynamics` and :class:`DynamicsFitter` — the whole fit, returning a
  :class:`~emgps_casadi.inference.lgssm.TVLGModel` and a :class:`FitReport` of what happened;
- :class:`GMMPrior` — the VB-GMM prior over tuples ``[x_k, u_k, x_{k+1}, y_k]`` (SPEC §2.1);
- :func:`niw_posterior`, :func:`condition_gaussian`, :func:`joint_from_conditional` — the NIW
  posterior and its conditioning (SPEC §2.2–2.3);
- :func:`identify` — the pooled noise-aware identification: latent-state maximum likelihood
  by IPOPT or EM, bias-compensated or naive least squares (SPEC §2.5), each also callable
  alone, and :func:`smooth_states` — the true states under an identified model.

Modules, each importing only those before it: :mod:`.posterior`, :mod:`.settings`,
:mod:`.prior`, :mod:`.latent` (containers, smoother, numeric likelihood), :mod:`.likelihood`
(the symbolic likelihood graph), :mod:`.identification`, :mod:`.fit`. Their helpers (parameter
packing, the graph, moment utilities) are imported from those modules.
"""

from .fit import DynamicsFitter, FitReport, cost_channel_values, dynamics_tuples, fit_dynamics
from .identification import bcls_fit, em_fit, identify, ipopt_fit, naive_fit
from .latent import IdentifiedModel, LatentStates, smooth_states
from .posterior import condition_gaussian, joint_from_conditional, niw_posterior
from .prior import GMMPrior, PriorMoments
from ..controllers import with_exploration
from .settings import DynamicsSettings

__all__ = [
    "DynamicsFitter",
    "DynamicsSettings",
    "FitReport",
    "GMMPrior",
    "IdentifiedModel",
    "LatentStates",
    "PriorMoments",
    "bcls_fit",
    "condition_gaussian",
    "cost_channel_values",
    "dynamics_tuples",
    "em_fit",
    "fit_dynamics",
    "identify",
    "ipopt_fit",
    "joint_from_conditional",
    "naive_fit",
    "niw_posterior",
    "smooth_states",
    "with_exploration",
]
