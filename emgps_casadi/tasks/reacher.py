"""MuJoCo's Reacher-v5 behind the task protocol (SPEC §12).

A Reacher task file (``models/reacher.toml``) has ``system = "reacher"``, conditions whose
``mean`` is the arm's initial state ``[q1, q2, q̇1, q̇2]`` and whose ``target`` is the fingertip's
target (world x, y, placed through the simulator), held-out ``[[test_conditions]]``, and a
``[cost]`` section (:class:`~emgps_casadi.config.ReacherCostConfig`). Each condition's cost is
``‖p(q) − t‖² + ρ‖u‖²``, ``w_K‖p(q_K) − t‖² + v_K‖q̇_K‖²`` at the end, a least-squares CasADi
cost whose Gauss–Newton expansion the learners use.

The success test: the fingertip within 0.02 m of the target at ``x_{K−1}`` and the tested torque
``‖u_{K−2}‖ ≤ 0.2`` (:mod:`emgps_casadi.envs.reacher.success` gives the reason). The yardsticks
are noise-aware iLQG and noise-blind iLQR on the simulator's derivatives, judged by Monte Carlo
on the environment (:mod:`emgps_casadi.evaluation.reacher_yardsticks`).
"""

from __future__ import annotations

import functools

import numpy as np

from ..controllers import LinearGaussianController
from ..envs.reacher import (Reacher, ReacherCondition, ReacherCost, ReacherGeometry, ReacherSuccessTest, fingertip,
                            fingertip_velocity, reacher_geometry)
from ..errors import UsageError
from .protocol import System, register_system

PD_GAINS = (1.0, 0.1)
"""``(k_p, k_d)`` of the drift start, the yardsticks' PD start (about critically damped at gear 200)."""
YARDSTICK_ROLLOUTS = 200
"""Monte-Carlo rollouts per yardstick and condition."""


class FingertipInput:
    """Reacher's policy input ``[x̃; p(q̃) − t; ṗ(x̃)]``: the measured state, the fingertip relative to the
    target and the fingertip's velocity, both from the measured state (SPEC §12).

    GPS's arm policies see the joint state, the end-effector points relative to the target and
    their velocities (``END_EFFECTOR_POINTS``, ``END_EFFECTOR_POINT_VELOCITIES``); the Reacher has
    one such point, the fingertip. Measured on ``models/reacher_ring.toml`` (3 seeds, GPS:MD and
    EM-GPS:MD, ``examples/reacher_ring.py``, ``docs/reacher_ring.md``): against ``[x̃; t]``, on the
    held-out targets GPS:MD's policy succeeds more often and EM-GPS:MD's about twice as often,
    EM-GPS:MD's cost median now below GPS:MD's on every seed.
    """

    def __init__(self, target, geometry: ReacherGeometry):
        self.target = np.asarray(target, dtype=float).reshape(2)
        self.geometry = geometry

    def __call__(self, obs) -> np.ndarray:
        x = np.asarray(obs, dtype=float)
        if x.shape[-1:] != (4,):
            raise UsageError(f"Reacher's policy input: expected measured states [..., 4], got shape {x.shape}")
        return np.concatenate([x, fingertip(x, self.geometry) - self.target, fingertip_velocity(x, self.geometry)],
                              axis=-1)

    def __repr__(self) -> str:
        return f"FingertipInput(target={self.target.tolist()})"


@register_system
class ReacherSystem(System):
    """The two-link arm of gymnasium's ``Reacher-v5`` with fixed targets per condition (SPEC §12)."""

    name = "reacher"
    nx, nu = 4, 2
    reference_names = {"oracle": "noise-aware iLQG", "lqr": "noise-blind iLQR"}
    em_defaults = {"cost_weight": 10.0, "revert_on_rise": True}
    """The step guard a nonlinear system needs (:attr:`EMSettings.revert_on_rise`); the cost weight
    scaled to costs ~1e3 times smaller than the point mass's."""
    gps_defaults = {"initialisation": "drift", "initial_variance": 0.1}
    """GPS starts from the PD controller with torque noise of std 0.32 (GPS's 5 would saturate the ±1 torques)."""
    study_defaults = {"seeds": (0, 1, 2),
                      "variants": ("GPS:PI", "GPS:iLQG", "GPS:MD", "EM-GPS:PI", "EM-GPS:iLQG", "EM-GPS:MD",
                                   "EM-GPS:MD/tested action", "EM-GPS:MD/step input",
                                   "EM-GPS:MD/step input+tested action", "EM-GPS:PI/step input+tested action",
                                   "EM-GPS:iLQG/step input+tested action"),
                      "baseline_iterations": 6, "em_iterations": 6, "evaluation_rollouts": 20,
                      "tested_action_weight": 0.03}
    """The paper's six rows and the departure rows about the policy and the test (those about the
    identification and the step rule are the point mass's; step input and tested action together
    from every baseline), 6 + 6 iterations, on three seeds (the table's *train min*: under a minute
    per cell on 2 cores, one to two on the ring task's six targets; ``docs/reacher_study/report.md``,
    ``docs/reacher_ring.md``). The tested-action weight is the point
    mass's 30 on the Reacher's costs, ~1e3 times smaller: EM from the PD start on both training
    targets of ``models/reacher.toml`` (seed 0, 8 iterations, 50 fresh rollouts each) passed 92 % and
    92 % without it, 100 % and 100 % at 0.01, 0.03 and 0.1, its cost within 0.6 % either way."""
    quick_study = {"variants": ("GPS:MD", "EM-GPS:MD"), "baseline_iterations": 1, "em_iterations": 1,
                   "baseline_rollouts": 5, "em_rollouts": 5, "evaluation_rollouts": 4, "n_rollouts": 3}
    """One baseline and EM-GPS from it, one iteration each (about 90 s): the pipeline working, not a result."""
    initial_variance = 1e-4
    """EM starts from the PD controller with its noise at EM's floor (the fit explores on its own)."""
    dynamics_defaults = {"exploration_variance": 0.2, "cost_scale": 1.0}
    """Exploration of std 0.45 on torques bounded by 1 (the point mass's 2.0 would clip most of
    them): measured on the drift start of condition 1, 10 rollouts, the fitted A is off the
    simulator's by up to 55 at 0.05 (the PD feedback makes x and u nearly collinear) and by 1-2 at
    0.2 and 0.5; the cost channel at the scale of the Reacher's costs."""

    def __init__(self, task):
        super().__init__(task)
        self.geometry = reacher_geometry()
        c = task.cost
        self._cost = ReacherCost(rho=c.rho, w_K=c.w_K, v_K=c.v_K, geometry=self.geometry)
        self._conditions = [self._condition(i, cond) for i, cond in enumerate(task.conditions)]

    def _condition(self, i: int, cond) -> ReacherCondition:
        mean = np.asarray(cond.mean, dtype=float)
        try:
            return ReacherCondition(q0=mean[:2], qdot0=mean[2:], target=cond.target, geometry=self.geometry)
        except UsageError as err:
            raise UsageError(f"conditions[{i}]: {err}") from None

    def reacher_condition(self, condition: int) -> ReacherCondition:
        """The condition as the environment and the yardsticks take it."""
        return self._conditions[condition]

    def make_env(self) -> Reacher:
        t = self.task
        env = Reacher(self._conditions, noise=t.noise.variance, noise_mode=t.noise.mode, horizon=t.horizon,
                      cost=self._cost, initial_covs=[c.cov for c in t.conditions])
        env.task = t
        return env

    def cost(self, condition: int):
        """The condition's cost with its target bound (:meth:`ReacherCost.for_target`), expanded with the task's Hessian."""
        return self._cost.for_target(self._conditions[condition].target, self.task.cost.hessian)

    def policy_input(self, condition: int) -> FingertipInput:
        """The global policy's input from ``condition``: :class:`FingertipInput` with its target."""
        return FingertipInput(self._conditions[condition].target, self.geometry)

    def success_test(self) -> ReacherSuccessTest:
        return ReacherSuccessTest([c.target for c in self._conditions], geometry=self.geometry)

    def drift_controller(self, variance: float, condition: int | None = None) -> LinearGaussianController:
        """A PD controller ``u = k_p (q* − q) − k_d q̇`` towards the inverse-kinematics solution nearest the start.

        ``q*`` is ``condition``'s goal; without one, the mean of the conditions' goals (one
        controller for every condition: a start, not a solution).
        """
        from ..evaluation.reacher_yardsticks import inverse_kinematics

        conds = self._conditions if condition is None else [self._conditions[condition]]
        goals = []
        for cond in conds:
            qs = inverse_kinematics(cond.target, self.geometry, q1_near=float(cond.q0[0]))
            goals.append(min(qs, key=lambda q: float(np.linalg.norm(q - cond.q0))))
        q_goal = np.mean(goals, axis=0)
        kp, kd = PD_GAINS
        F = np.hstack([-kp * np.eye(2), -kd * np.eye(2)])
        return LinearGaussianController.constant(self.horizon, 4, 2, e=kp * q_goal, variance=variance, F=F)

    def yardstick_controllers(self, condition: int, controller_variance: float = 1e-6) -> dict:
        """Noise-aware iLQG (``"oracle"``) and noise-blind iLQR (``"lqr"``) from ``condition`` (SPEC §12)."""
        from ..evaluation.reacher_yardsticks import reacher_yardsticks

        t = self.task
        plan = t.noise.variance if t.noise.mode == "measurement" else 0.0
        ys = reacher_yardsticks(self._conditions[condition], plan, self._cost, t.horizon, controller_variance=controller_variance)
        return {"oracle": ys.noise_aware.controller, "lqr": ys.noise_blind.controller}

    def reference_costs(self, condition: int) -> dict | None:
        """Noise-aware iLQG (``"oracle"``) and noise-blind iLQR (``"lqr"``), Monte Carlo on the environment (SPEC §12).

        ``None`` under ``noise.mode = "initial"`` (the yardsticks plan for measurement noise).
        The Monte Carlo starts from the condition's mean state. Computed once per task and
        condition in a process (a baseline and the EM-GPS run after it meet the same ones).
        """
        if self.task.noise.mode != "measurement":
            return None
        return dict(_reference_costs(self.task, condition))


@functools.lru_cache(maxsize=64)
def _reference_costs(task, condition: int) -> tuple:
    from ..evaluation.reacher_yardsticks import evaluate, reacher_yardsticks

    system = ReacherSystem(task)
    cond = system.reacher_condition(condition)
    ys = reacher_yardsticks(cond, task.noise.variance, system._cost, task.horizon)
    out = []
    for key, res in (("oracle", ys.noise_aware), ("lqr", ys.noise_blind)):
        ev = evaluate(res.controller, cond, task.noise.variance, YARDSTICK_ROLLOUTS, seed=condition,
                      cost=system._cost).summary()
        out += [(key, ev["mean_cost"]), (f"{key}_success", ev["success_rate"])]
    return tuple(out)
