"""Dynamics fitting: time-varying linear-Gaussian models with a cost channel (SPEC §2).

- :class:`DynamicsSettings` — every option and default, one frozen dataclass;
- :class:`GMMPrior` — the VB-GMM prior over tuples ``[x_k, u_k, x_{k+1}, y_k]`` (SPEC §2.1);
- :func:`niw_posterior`, :func:`condition_gaussian` — the NIW posterior and its conditioning
  (SPEC §2.2–2.3);
- :func:`identify` — the pooled noise-aware identification: latent-state maximum likelihood
  by IPOPT or EM, bias-compensated or naive least squares (SPEC §2.5);
- :func:`fit_dynamics` and :class:`DynamicsFitter` — the whole fit, returning a
  :class:`~emgps_casadi.inference.lgssm.TVLGModel`.
"""

from .fit import DynamicsFitter, FitReport, check_trajectories, cost_channel_values, dynamics_tuples, fit_dynamics
from .identify import (
    IdentifiedModel,
    LatentStates,
    bcls_fit,
    em_fit,
    identification_lgssm,
    identify,
    naive_fit,
    smooth_states,
)
from .likelihood import identification_loglik_function, ipopt_fit, pack_theta, unpack_theta
from .posterior import condition_gaussian, empirical_moments, floor_eigenvalues, joint_from_conditional, niw_posterior
from .prior import GMMPrior, PriorMoments
from .settings import DynamicsSettings, with_exploration

__all__ = [
    "DynamicsFitter",
    "DynamicsSettings",
    "FitReport",
    "GMMPrior",
    "IdentifiedModel",
    "LatentStates",
    "PriorMoments",
    "bcls_fit",
    "check_trajectories",
    "condition_gaussian",
    "cost_channel_values",
    "dynamics_tuples",
    "em_fit",
    "empirical_moments",
    "fit_dynamics",
    "floor_eigenvalues",
    "identification_lgssm",
    "identification_loglik_function",
    "identify",
    "ipopt_fit",
    "joint_from_conditional",
    "naive_fit",
    "niw_posterior",
    "pack_theta",
    "smooth_states",
    "unpack_theta",
    "with_exploration",
]
