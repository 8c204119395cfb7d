"""Environments: the GPS-style point mass (SPEC §1), registered as ``emgps/PointMass-v0``."""

import gymnasium as gym

from .pointmass import PointMass, drift_controller, exact_linear_dynamics, proportional_controller

if "emgps/PointMass-v0" not in gym.registry:
    gym.register(id="emgps/PointMass-v0", entry_point="emgps_casadi.envs.pointmass:PointMass")

__all__ = ["PointMass", "drift_controller", "exact_linear_dynamics", "proportional_controller"]
