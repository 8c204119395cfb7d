"""MuJoCo's Reacher-v5 as a system: geometry, environment, cost and the simulator's derivatives (SPEC §12).

Registered as ``emgps/Reacher-v0`` (``gymnasium.make("emgps/Reacher-v0", conditions=..., noise=...)``).
"""

from .condition import ReacherCondition, check_target
from .cost import ReacherCost, cost_functions
from .derivatives import SimulatorDerivatives, linearize_trajectory
from .env import Reacher
from .model import (
    ReacherGeometry,
    fingertip,
    fingertip_function,
    geometry_from_model,
    reacher_frame_skip,
    reacher_geometry,
    reacher_model,
)

__all__ = [
    "Reacher",
    "ReacherCondition",
    "ReacherCost",
    "ReacherGeometry",
    "SimulatorDerivatives",
    "check_target",
    "cost_functions",
    "fingertip",
    "fingertip_function",
    "geometry_from_model",
    "linearize_trajectory",
    "reacher_frame_skip",
    "reacher_geometry",
    "reacher_model",
]
