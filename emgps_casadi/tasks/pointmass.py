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
    em_defaults = {"revert_on_rise": True, "newton_steps": 20, "newton_gradient_tol": 1e-4}
    """Newton's iteration run to a scaled gradient of 1e-4 (at most 20 steps): with the small process
    noise below, five steps an iteration leave the late gains short of the optimum's from the LQR start,
    and from the drift start a step can ask for actions beyond the bounds (``docs/em_optimum.md``
    against ``docs/em_process_noise_prior.md``).
    EM's step guard (:attr:`EMSettings.revert_on_rise`), as on the Reacher: the point mass is linear only
    inside its action bounds, and a step that asks for more (from a far-off start, or with the
    tested-action penalty) has its actions clipped, its next fit absorbs them as process noise, and
    EM can go on from a model that no longer holds. Measured on the study's rows from GPS:PI and
    GPS:MD, ten seeds (``docs/point_mass_step_guard.md``): with the fit below, on the applied actions,
    it seldom reverts and changes no row by more than its interval; with the fit on the planned
    actions it kept one condition of most seeds from GPS:PI from diverging."""
    dynamics_defaults = {"process_noise_prior_strength": 300.0, "process_noise_prior_scale": 3e-5,
                         "fit_actions": "applied", "buffer_length": 15}
    """The latent fit's process noise shrunk towards 3e-5 by an inverse-Wishart prior, on the applied
    actions (SPEC §2.5 fill). The point mass has no process noise, yet the maximum-likelihood fit finds
    ``Q_pos`` of 1e-4 … 1e-3, and the planned late gains, which the success test hinges on, grow with it.
    A small ``Q`` lets a step whose actions go beyond the bounds break the fit on the planned actions:
    clipped, they are not what the system followed, IPOPT's identification runs to hundreds of
    iterations, and EM stalls far above the optimum (with five Newton steps,
    ``docs/em_process_noise_prior.md``); on the applied actions the linear model holds again. Ten seeds,
    both starts: ``docs/em_optimum.md`` (these defaults) and ``docs/em_optimum_mle/em_optimum.md``
    (the maximum-likelihood fit on the planned actions, five Newton steps, five iterations pooled).
    The fit pools the rollouts of the last 15 iterations (every iteration of the drift start's 15),
    not GPS's five: the truth is linear and time-invariant and the fit is on the applied actions, so
    an old rollout tells as much as a new one, and what is left between EM's late gains and the
    optimum's once ``Q`` is small is the fitted ``A``, ``B``, whose error falls with the data
    (``docs/em_optimum_buffer5/em_optimum.md``: the same ten seeds with five iterations pooled)."""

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
