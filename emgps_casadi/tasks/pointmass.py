"""The GPS-style point mass behind the task protocol (SPEC §1, §10)."""

from __future__ import annotations

from ..controllers import LinearGaussianController
from .. import envs
from ..evaluation.success_test import SuccessTest
from .protocol import System, register_system


@register_system
class PointMassSystem(System):
    """The point mass of SPEC §1: exactly linear without walls, the paper's success test (SPEC §10)."""

    name = "pointmass"
    nx, nu = 4, 2

    def make_env(self):
        return envs.PointMass(self.task)

    def cost(self, condition: int):
        """The task's quadratic cost (the same for every condition)."""
        return self.task.make_cost()

    def success_test(self) -> SuccessTest:
        """The paper's two ellipses around the task's target (SPEC §10)."""
        return SuccessTest.for_task(self.task)

    def exact_linear_model(self):
        """The closed form of SPEC §1; ``None`` with walls or a speed cap, which make the system nonlinear."""
        p = self.task.physics
        return None if p.walls or p.speed_cap is not None else envs.exact_linear_dynamics(self.task)

    def drift_controller(self, variance: float, condition: int | None = None) -> LinearGaussianController:
        """:func:`emgps_casadi.envs.pointmass.drift_controller`: reaches the target from the mean start at the last step."""
        return envs.drift_controller(self.task, variance)
