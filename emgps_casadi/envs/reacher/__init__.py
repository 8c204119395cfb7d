"""MuJoCo's Reacher-v5 as a system: geometry, environment, cost, the simulator's derivatives and the
success test (SPEC §12); the iterative yardsticks and their Monte Carlo are in
:mod:`emgps_casadi.evaluation.reacher_yardsticks`.

Registered as ``emgps/Reacher-v0`` (``gymnasium.make("emgps/Reacher-v0", conditions=..., noise=...)``).
"""

from .condition import ReacherCondition, check_target
from .cost import ReacherCost, cost_functions
from .derivatives import SimulatorDerivatives, linearize_trajectory
from .env import Reacher
from .success import ACTION_RADIUS, SUCCESS_RADIUS, ReacherSuccessTest, reacher_success
from .model import (
    ReacherGeometry,
    fingertip,
    fingertip_function,
    fingertip_velocity,
    geometry_from_model,
    reacher_frame_skip,
    reacher_geometry,
    reacher_model,
)

__all__ = [
    "ACTION_RADIUS",
    "SUCCESS_RADIUS",
    "Reacher",
    "ReacherCondition",
    "ReacherCost",
    "ReacherGeometry",
    "ReacherSuccessTest",
    "SimulatorDerivatives",
    "check_target",
    "cost_functions",
    "fingertip",
    "fingertip_function",
    "fingertip_velocity",
    "geometry_from_model",
    "linearize_trajectory",
    "reacher_frame_skip",
    "reacher_geometry",
    "reacher_model",
    "reacher_success",
]
