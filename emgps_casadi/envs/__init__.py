"""Environments: the GPS-style point mass (SPEC §1), registered as ``emgps/PointMass-v0``.

``import emgps_casadi`` imports this module, so ``gymnasium.make("emgps/PointMass-v0")`` works
after importing the package.
"""

import gymnasium as gym

# the starting controllers moved to ``emgps_casadi.controllers``; re-exported for old imports
from ..controllers import drift_controller, proportional_controller
from .pointmass import PointMass, exact_linear_dynamics

ENV_ID = "emgps/PointMass-v0"

if ENV_ID not in gym.registry:
    gym.register(id=ENV_ID, entry_point="emgps_casadi.envs.pointmass:PointMass")

__all__ = ["ENV_ID", "PointMass", "drift_controller", "exact_linear_dynamics", "proportional_controller"]
