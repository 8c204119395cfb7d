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
    em_defaults = {"revert_on_rise": True}
    """EM's step guard (:attr:`EMSettings.revert_on_rise`), as on the Reacher: the point mass is linear only
    inside its action bounds, and a step that asks for more (from a far-off start, or with the
    tested-action penalty) has its actions clipped, its next fit absorbs them as process noise, and
    EM can go on from a model that no longer holds. Measured on the study's rows from GPS:PI and
    GPS:MD, ten seeds (``docs/point_mass_step_guard.md``): from GPS:MD it never reverts (the runs are
    identical), from GPS:PI it keeps one condition of most seeds from diverging."""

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
