"""Environments: the GPS-style point mass (SPEC §1), registered as ``emgps/PointMass-v0``, and
MuJoCo's Reacher (SPEC §12, :mod:`.reacher`), registered as ``emgps/Reacher-v0``.

``import emgps_casadi`` imports this module, so ``gymnasium.make("emgps/PointMass-v0")`` works
after importing the package. The Reacher's names are loaded on first use, so importing the
package does not import MuJoCo.
"""

import gymnasium as gym

from .pointmass import PointMass, drift_controller, exact_linear_dynamics, proportional_controller

ENV_ID = "emgps/PointMass-v0"
REACHER_ENV_ID = "emgps/Reacher-v0"

if ENV_ID not in gym.registry:
    gym.register(id=ENV_ID, entry_point="emgps_casadi.envs.pointmass:PointMass")
if REACHER_ENV_ID not in gym.registry:
    gym.register(id=REACHER_ENV_ID, entry_point="emgps_casadi.envs.reacher.env:Reacher")

_REACHER_NAMES = ("Reacher", "ReacherCondition", "ReacherCost")


def __getattr__(name):
    if name in _REACHER_NAMES:
        from . import reacher

        return getattr(reacher, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = ["ENV_ID", "PointMass", "REACHER_ENV_ID", "Reacher", "ReacherCondition", "ReacherCost",
           "drift_controller", "exact_linear_dynamics", "proportional_controller"]
