"""The GPS-style point mass on pymunk, with noisy state measurements (SPEC §1).

Per step of ``dt`` (velocity actuation, GPS's Box2D point mass with gravity on):
the body's velocity is set to the action ``u``, gravity acts for ``dt``, Box2D's linear
damping scales the velocity by ``(1 - c·dt)``, and the position integrates with the new
velocity::

    v' = (u + g·dt)(1 - c·dt),        p' = p + dt·v'.

Pymunk's own damping law differs from Box2D's, and Chipmunk integrates positions *before*
velocities within a step (``p' = p + dt·v``, the old velocity), so the velocity law is applied
here before each ``Space.step`` and the body's ``velocity_func`` keeps that velocity: pymunk
then integrates ``p' = p + dt·v'`` (walls, when on, are enforced on the position).
Under ``actuation="acceleration"`` the mass is second order: ``v' = (v + (u + g)·dt)(1 - c·dt)``.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pymunk

from ..config import Task
from ..controllers import LinearGaussianController
from ..numerics import sample_gaussian
from ..errors import UsageError, finite_array

BODY_RADIUS = 0.5
WALL_BOX = ((-20.0, 0.0), (20.0, 40.0))


def exact_linear_dynamics(task: Task | None = None):
    """Return ``(A, B, c)`` with ``x' = A x + B u + c`` for the task's point mass (no walls, no cap).

    This is the closed form of SPEC §1, the reference the pymunk physics is tested against.
    """
    task = Task() if task is None else task
    p = task.physics
    dt, g = p.dt, np.asarray(p.gravity, dtype=float)
    damp = 1.0 - p.damping * dt
    I2, Z2 = np.eye(2), np.zeros((2, 2))
    if p.actuation == "velocity":
        A = np.block([[I2, Z2], [Z2, Z2]])
        B = np.vstack([dt * damp * I2, damp * I2])
    else:
        A = np.block([[I2, dt * damp * I2], [Z2, damp * I2]])
        B = np.vstack([dt * dt * damp * I2, dt * damp * I2])
    vg = damp * g * dt
    c = np.concatenate([dt * vg, vg])
    return A, B, c


def _keep_velocity(body, gravity, damping, dt) -> None:
    """A pymunk ``velocity_func`` that leaves the velocity set by the environment unchanged."""


class PointMass(gym.Env):
    """A 2-D point mass whose state ``[px, py, vx, vy]`` is measured with Gaussian noise.

    Parameters
    ----------
    task : Task, optional
        The task (physics, noise, horizon, cost, conditions); defaults to ``Task()``, the
        contents of ``models/pointmass.toml``.
    noise, noise_mode, actuation, horizon : optional overrides of the task's settings.

    Observations are the measured state ``x̃ = x + N(0, ϖI)``; the true state is in
    ``info["state"]``. The reward is ``-Y_k(x_k, u_k)`` on the true state. Episodes are
    truncated after ``horizon`` steps. ``reset(options={"condition": c})`` draws the initial
    state from condition ``c``; ``reset(options={"x0": x})`` starts from the given true state.
    """

    metadata = {"render_modes": []}

    def __init__(self, task: Task | None = None, *, noise=None, noise_mode=None, actuation=None, horizon=None):
        task = Task() if task is None else task
        changes = {}
        if noise is not None:
            changes["noise__variance"] = noise
        if noise_mode is not None:
            changes["noise__mode"] = noise_mode
        if actuation is not None:
            changes["physics__actuation"] = actuation
        if horizon is not None:
            changes["horizon"] = horizon
        self.task = task.replace(**changes) if changes else task
        self.cost = self.task.make_cost()
        self.horizon = self.task.horizon
        self.conditions = self.task.conditions
        phys = self.task.physics
        lim = phys.action_limit
        self.action_space = gym.spaces.Box(-lim, lim, shape=(2,), dtype=np.float64)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, shape=(4,), dtype=np.float64)
        self._build_space()
        self._state = np.zeros(4)
        self._k = 0

    # -- physics ----------------------------------------------------------------------------
    def _build_space(self) -> None:
        phys = self.task.physics
        self.space = pymunk.Space()
        self.space.gravity = tuple(phys.gravity)
        self.body = pymunk.Body(mass=1.0, moment=pymunk.moment_for_circle(1.0, 0, BODY_RADIUS))
        # The velocity law of SPEC §1 is applied in step(); pymunk must not add its own
        # gravity and damping on top of it.
        self.body.velocity_func = _keep_velocity
        shape = pymunk.Circle(self.body, BODY_RADIUS)
        shape.elasticity = 0.0
        shape.friction = 0.0
        self.space.add(self.body, shape)

    def _next_velocity(self, u: np.ndarray) -> np.ndarray:
        """Return ``v'`` by Box2D's law ``v' = v_pre (1 - c·dt)`` (SPEC §1), capped if configured."""
        phys = self.task.physics
        g = np.asarray(phys.gravity, dtype=float)
        dt = phys.dt
        if phys.actuation == "velocity":
            v_pre = u + g * dt
        else:
            v_pre = np.asarray(self.body.velocity, dtype=float) + (u + g) * dt
        v_new = v_pre * (1.0 - phys.damping * dt)
        if phys.speed_cap is not None:
            speed = np.linalg.norm(v_new)
            if speed > phys.speed_cap:
                v_new *= phys.speed_cap / speed
        return v_new

    def _contain(self) -> None:
        """Keep the body inside GPS's box: a wall stops the motion into it (inelastic contact).

        Velocity actuation overwrites the velocity every step and moves up to 2 units per step,
        so pymunk's contact impulses would be lost (and thin walls tunnelled); the box is
        therefore enforced on the position directly, the body's radius included.
        """
        (x0, y0), (x1, y1) = WALL_BOX
        lo = np.array([x0, y0]) + BODY_RADIUS
        hi = np.array([x1, y1]) - BODY_RADIUS
        p = np.asarray(self.body.position, dtype=float)
        v = np.asarray(self.body.velocity, dtype=float)
        clipped = np.clip(p, lo, hi)
        hit = clipped != p
        if np.any(hit):
            v[hit] = 0.0
            self._set_state(np.concatenate([clipped, v]))

    def _set_state(self, x: np.ndarray) -> None:
        self.body.position = (float(x[0]), float(x[1]))
        self.body.velocity = (float(x[2]), float(x[3]))
        self.body.angle = 0.0
        self.body.angular_velocity = 0.0
        self.space.reindex_shapes_for_body(self.body)

    def _get_state(self) -> np.ndarray:
        p, v = self.body.position, self.body.velocity
        return np.array([p.x, p.y, v.x, v.y], dtype=float)

    def _observe(self, x: np.ndarray) -> np.ndarray:
        noise = self.task.noise
        if noise.mode == "measurement" and noise.variance > 0:
            return x + np.sqrt(noise.variance) * self.np_random.standard_normal(4)
        return x.copy()

    # -- gymnasium API ------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        options = {} if options is None else dict(options)
        unknown = set(options) - {"condition", "x0"}
        if unknown:
            raise UsageError(f"unknown reset option(s) {sorted(unknown)}; use 'condition' or 'x0'")
        condition = int(options.get("condition", 0))
        if not 0 <= condition < len(self.conditions):
            raise UsageError(f"condition {condition} out of range: the task has {len(self.conditions)} conditions")
        if "x0" in options and options["x0"] is not None:
            x = finite_array("x0 [px, py, vx, vy]", np.ravel(options["x0"]), shape=(4,))
        else:
            x = sample_gaussian(*self.conditions[condition].moments(), self.np_random)
        noise = self.task.noise
        if noise.mode == "initial" and noise.variance > 0:
            x = x + np.sqrt(noise.variance) * self.np_random.standard_normal(4)
        self._set_state(x)
        self._state = self._get_state()
        self._k = 0
        return self._observe(self._state), {"state": self._state.copy(), "condition": condition, "step": 0}

    def step(self, action):
        u = finite_array("action", np.ravel(action), shape=(2,))
        lim = self.task.physics.action_limit
        u = np.clip(u, -lim, lim)
        x = self._state
        reward = -float(self.cost.value(x, u))
        v_new = self._next_velocity(u)
        self.body.velocity = (float(v_new[0]), float(v_new[1]))
        self.space.step(self.task.physics.dt)
        if self.task.physics.walls:
            self._contain()
        self._state = self._get_state()
        self._k += 1
        truncated = self._k >= self.horizon
        info = {"state": self._state.copy(), "cost": -reward, "step": self._k}
        return self._observe(self._state), reward, False, truncated, info


# -- starting controllers for the point mass (SPEC §1) -----------------------------------------
def proportional_controller(task: Task | None = None, gain: float = 4.0, variance: float = 0.5):
    """Return ``u = -gain (p̃ - p*) + η``, ``η ~ N(0, variance·I)``: proportional feedback on the position.

    A simple data-collecting controller (SPEC §2.5's identification checks); it acts on
    whatever state it is given, the measured one in a rollout.
    """
    task = Task() if task is None else task
    F = np.zeros((task.nu, task.nx))
    F[0, 0] = F[1, 1] = -gain
    e = gain * np.asarray(task.cost.x_target[:2], dtype=float)
    return LinearGaussianController.constant(task.horizon, task.nx, task.nu, e=e, variance=variance, F=F)


def drift_controller(task: Task | None = None, variance: float = 0.5):
    """Return a deliberately weak start: no feedback, a constant feed-forward whose open-loop drift
    from the mean training start reaches the target at the last step, ``Σ = variance·I``.

    The feed-forward is solved on the exact model (walls and speed cap ignored), so it holds under
    either actuation; under acceleration actuation the velocity-actuation formula this replaced
    ended at [3.96, 5.67] instead of [5, 20].
    """
    task = Task() if task is None else task
    A, B, c = exact_linear_dynamics(task)
    K, nx, nu = task.horizon, task.nx, task.nu
    start = np.mean([cond.mean for cond in task.conditions], axis=0)
    # x_{K+1} = A^K x_1 + Σ_k A^{K−k} (B u + c): affine in a constant u
    M, d, x = np.zeros((nx, nu)), np.zeros(nx), np.asarray(start, float)
    for _ in range(K):
        M, d, x = A @ M + B, A @ d + c, A @ x
    target = np.asarray(task.cost.x_target, float)[:2]
    e = np.linalg.lstsq(M[:2], target - (x + d)[:2], rcond=None)[0]
    return LinearGaussianController.constant(K, nx, nu, e=e, variance=variance)
