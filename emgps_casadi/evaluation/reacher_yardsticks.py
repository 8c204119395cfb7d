"""The Reacher's yardsticks from the simulator's derivatives, and their Monte-Carlo evaluation (SPEC §12).

:class:`ReacherPlant` is the Reacher as :mod:`emgps_casadi.trajopt.ilqg` sees it: noise-free
rollouts on the simulator (actions clipped as the environment clips them), the environment
step's ``(A_k, B_k, c_k)`` from :class:`SimulatorDerivatives` and the cost's expansion.
:func:`reacher_yardsticks` runs noise-aware iLQG and noise-blind iLQR from PD rollouts towards
both inverse-kinematics elbow solutions and keeps, per variant, the start of lower planned
cost: from ``u = 0`` iLQR drives targets behind the start into the elbow limit and stalls
(SPEC §12). :func:`evaluate` judges any controller on ``x̃`` by Monte Carlo on the environment, with the
success test of :mod:`emgps_casadi.envs.reacher.success`.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from ..controllers import LinearGaussianController
from ..envs.reacher import (
    ACTION_RADIUS,
    SUCCESS_RADIUS,
    Reacher,
    ReacherCondition,
    ReacherCost,
    ReacherGeometry,
    SimulatorDerivatives,
    reacher_success,
)
from ..errors import UsageError
from ..trajopt.ilqg import ILQGResult, ilqg

PD_GAINS = (1.0, 0.1)
"""``(k_p, k_d)`` of the PD starts: about critically damped with the gear of 200 (~10 steps to settle)."""


class ReacherPlant:
    """One Reacher condition as an iLQG system (see :mod:`emgps_casadi.trajopt.ilqg`)."""

    nx, nu = 4, 2

    def __init__(self, condition: ReacherCondition, cost: ReacherCost | None = None, horizon: int = 50,
                 derivatives: SimulatorDerivatives | None = None):
        if not isinstance(condition, ReacherCondition):
            raise UsageError(f"condition must be a ReacherCondition, got {type(condition).__name__}")
        if int(horizon) != horizon or horizon < 2:
            raise UsageError(f"horizon: must be an integer of at least 2, got {horizon!r}")
        self.condition = condition
        self.derivatives = SimulatorDerivatives() if derivatives is None else derivatives
        self.cost = ReacherCost(geometry=self.derivatives.geometry) if cost is None else cost
        self.K = int(horizon)
        self.x0 = condition.x0
        self.target = np.asarray(condition.target, float)
        self.lower, self.upper = self.derivatives.ctrl_lo.copy(), self.derivatives.ctrl_hi.copy()

    def rollout(self, policy):
        """The noise-free trajectory under ``policy(k, x)``: ``X [K+1, 4]``, ``U [K, 2]`` as applied (clipped).

        A policy that returns non-finite actions leaves NaN from that step on (the line search rejects it).
        """
        X, U = np.full((self.K + 1, 4), np.nan), np.full((self.K, 2), np.nan)
        X[0] = self.x0
        for k in range(self.K):
            u = np.asarray(policy(k, X[k]), dtype=float)
            if u.shape != (2,) or not np.all(np.isfinite(u)):
                break
            U[k] = np.clip(u, self.lower, self.upper)
            X[k + 1] = self.derivatives.step(X[k], U[k], self.target)
            if not np.all(np.isfinite(X[k + 1])):
                break
        return X, U

    def linearize(self, X, U):
        return self.derivatives.linearize(X, U, self.target)

    def expand(self, X, U, hessian: str):
        C, c, k = self.cost.expand_running(X[:-1], U, self.target, hessian=hessian)
        CK, cK, kK = self.cost.expand_final(X[-1], self.target, hessian=hessian)
        return C, c, k, CK, cK, kK


def inverse_kinematics(target, geometry: ReacherGeometry, q1_near: float = 0.0) -> list[np.ndarray]:
    """The arm angles ``[q1, q2]`` that put the fingertip on ``target``: both elbow solutions inside the
    elbow's range, the shoulder angle taken nearest ``q1_near`` (the shoulder is unlimited)."""
    g = geometry
    r1, r2 = np.asarray(g.r1, float), np.asarray(g.r2, float)
    l1, l2 = np.hypot(*r1), np.hypot(*r2)
    p1, p2 = np.arctan2(r1[1], r1[0]), np.arctan2(r2[1], r2[0])  # the links' angles in their bodies
    d = np.asarray(target, float) - np.asarray(g.base, float)
    cos_b = np.clip((d @ d - l1**2 - l2**2) / (2 * l1 * l2), -1.0, 1.0)
    out = []
    for beta in (np.arccos(cos_b), -np.arccos(cos_b)):
        th1 = np.arctan2(d[1], d[0]) - np.arctan2(l2 * np.sin(beta), l1 + l2 * np.cos(beta))
        q1 = th1 - p1
        q1 += 2 * np.pi * np.round((q1_near - q1) / (2 * np.pi))
        q2 = (beta - p2 + p1 + np.pi) % (2 * np.pi) - np.pi
        lo, hi = g.elbow_range
        if lo <= q2 <= hi and not any(np.allclose([q1, q2], q) for q in out):
            out.append(np.array([q1, q2]))
    return out


def pd_policy(q_goal, gains=PD_GAINS):
    """``u = k_p (q* − q) − k_d q̇`` (clipped by the rollout)."""
    kp, kd = gains
    q_goal = np.asarray(q_goal, float)
    return lambda k, x: kp * (q_goal - x[:2]) - kd * x[2:]


class Yardsticks(NamedTuple):
    """The noise-aware iLQG and noise-blind iLQR of one condition, each the better of its starts."""

    noise_aware: ILQGResult
    noise_blind: ILQGResult
    starts: dict
    """Per variant, the planned cost reached from each start (``"elbow+"``, ``"elbow-"``)."""


def reacher_yardsticks(condition: ReacherCondition, noise: float, cost: ReacherCost | None = None,
                       horizon: int = 50, controller_variance: float = 1e-6, system: ReacherPlant | None = None,
                       **ilqg_options) -> Yardsticks:
    """Run both iterative yardsticks of SPEC §12 on one condition under measurement noise ϖ = ``noise``."""
    system = ReacherPlant(condition, cost, horizon) if system is None else system
    qs = inverse_kinematics(condition.target, system.derivatives.geometry, q1_near=float(condition.q0[0]))
    if not qs:
        raise UsageError(f"target {condition.target.tolist()}: no inverse-kinematics solution in the elbow range")
    names = ["elbow+", "elbow-"][:len(qs)]
    best, starts = {}, {"noise_aware": {}, "noise_blind": {}}
    for variant, plan in (("noise_aware", noise), ("noise_blind", 0.0)):
        for name, q in zip(names, qs):
            res = ilqg(system, pd_policy(q), noise, plan_noise=plan, controller_variance=controller_variance, **ilqg_options)
            res.info["start"] = name
            starts[variant][name] = res.planned_cost
            if variant not in best or res.planned_cost < best[variant].planned_cost:
                best[variant] = res
    return Yardsticks(best["noise_aware"], best["noise_blind"], starts)


# -- Monte Carlo on the environment ------------------------------------------------------------------
class Evaluation(NamedTuple):
    """Monte Carlo of a controller on ``x̃`` in the true environment (one condition)."""

    costs: np.ndarray
    """``[N]`` ``Σ_k ℓ(x_k, u_k) + ℓ_K(x_K)`` on the true states."""
    returns: np.ndarray
    """``[N]`` Reacher-v5's own return ``Σ_k (−‖p − t‖ − ‖u_k‖²)``."""
    success: np.ndarray
    """``[N]`` the success test (:func:`emgps_casadi.envs.reacher.reacher_success`)."""
    clipped: np.ndarray
    """``[N]`` clipped action components per rollout."""
    limit_steps: np.ndarray
    """``[N]`` steps with the elbow at its limit per rollout."""
    states: np.ndarray
    actions: np.ndarray

    def summary(self) -> dict:
        n = self.costs.size
        se = lambda v: float(v.std(ddof=1) / np.sqrt(n)) if n > 1 else float("nan")  # noqa: E731
        return {"n": int(n), "mean_cost": float(self.costs.mean()), "se_cost": se(self.costs),
                "mean_return": float(self.returns.mean()), "se_return": se(self.returns),
                "success_rate": float(self.success.mean()),
                "clipped_per_rollout": float(self.clipped.mean()),
                "rollouts_with_clipping": float(np.mean(self.clipped > 0)),
                "limit_steps_per_rollout": float(self.limit_steps.mean())}


def evaluate(controller: LinearGaussianController, condition: ReacherCondition, noise: float,
             n_rollouts: int = 200, seed: int = 0, cost: ReacherCost | None = None,
             radius: float = SUCCESS_RADIUS, action_radius: float = ACTION_RADIUS) -> Evaluation:
    """Roll the Reacher ``n_rollouts`` times from ``condition``, the controller acting on ``x̃ = x + N(0, ϖ I)``."""
    if not isinstance(controller, LinearGaussianController) or (controller.nx, controller.nu) != (4, 2):
        raise UsageError("controller must be a LinearGaussianController with nx = 4, nu = 2")
    if int(n_rollouts) != n_rollouts or n_rollouts < 1:
        raise UsageError(f"n_rollouts: must be a positive integer, got {n_rollouts!r}")
    K = controller.K
    env = Reacher([condition], noise=noise, horizon=K, cost=cost, seed=seed)
    rng = np.random.default_rng(np.random.SeedSequence(int(seed)).spawn(1)[0])  # the action noise's own stream
    N = int(n_rollouts)
    costs, returns = np.zeros(N), np.zeros(N)
    clipped, limits = np.zeros(N, int), np.zeros(N, int)
    X, U = np.empty((N, K + 1, 4)), np.empty((N, K, 2))
    for i in range(N):
        obs, info = env.reset(options={"condition": 0})
        X[i, 0] = info["state"]
        for k in range(K):
            u = controller.act(k, obs, rng)
            obs, _, _, _, info = env.step(u)
            U[i, k] = np.clip(u, env.action_space.low, env.action_space.high)
            X[i, k + 1] = info["state"]
            costs[i] += info["cost"]
            returns[i] += info["env_reward"]
        costs[i] += info["final_cost"]
        clipped[i], limits[i] = env.episode_clipped, env.episode_limit_steps
    env.close()
    success = reacher_success(X, U, condition.target, radius=radius, action_radius=action_radius,
                              geometry=env.geometry)
    return Evaluation(costs, returns, success, clipped, limits, X, U)
