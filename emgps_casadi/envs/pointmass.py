"""The GPS-style point mass on pymunk, with noisy state measurements (SPEC §1).

Per step of ``dt`` (velocity actuation, GPS's Box2D point mass with gravity on):
the body's velocity is set to the action ``u``, gravity acts for ``dt``, Box2D's linear
damping scales the velocity by ``(1 - c·dt)``, and the position integrates with the new
velocity::

    v' = (u + g·dt)(1 - c·dt),        p' = p + dt·v'.

Pymunk's own damping law differs from Box2D's, and Chipmunk integrates positions *before*
velocities within a step (``p' = p + dt·v``, the old velocity), so the velocity law is applied
here before each ``Space.step`` and pymunk's own velocity update, with no gravity and no damping
in the space, keeps that velocity: pymunk then integrates ``p' = p + dt·v'`` (walls, when on, are
enforced on the position).
Under ``actuation="acceleration"`` the mass is second order: ``v' = (v + (u + g)·dt)(1 - c·dt)``.
"""

from __future__ import annotations

import gymnasium as gym
from gymnasium.utils import seeding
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


class _Bodies:
    """``n`` point masses in one pymunk ``Space``, stepped together: one environment's body, or a
    lockstep batch of rollouts (:meth:`PointMass.reset_batch`). The bodies have no shapes, so they
    never touch one another; the walls, when on, are enforced on the positions (:meth:`_contain`).

    The velocity law of SPEC §1 is applied before each ``Space.step``. Pymunk must not add its own
    gravity and damping on top of it: with the space's gravity zero and its damping 1 its velocity
    update is ``v·1 + 0·dt``, which keeps the velocity set bit for bit (without a Python callback
    per body and step, which cost about 5 µs each).
    """

    def __init__(self, physics, n: int):
        self.physics = physics
        self.space = pymunk.Space()
        self.space.gravity, self.space.damping = (0.0, 0.0), 1.0
        self.bodies = [pymunk.Body(mass=1.0, moment=pymunk.moment_for_circle(1.0, 0, BODY_RADIUS)) for _ in range(n)]
        self.space.add(*self.bodies)
        self.states = np.zeros((n, 4))

    def set(self, states: np.ndarray) -> None:
        """Place the bodies at ``states [n, 4]`` (position and velocity)."""
        self.states = np.array(states, dtype=float).reshape(len(self.bodies), 4)
        for body, x in zip(self.bodies, self.states):
            body.position, body.velocity = (float(x[0]), float(x[1])), (float(x[2]), float(x[3]))
            body.angle, body.angular_velocity = 0.0, 0.0

    def _next_velocity(self, u: np.ndarray) -> np.ndarray:
        """Return ``v'`` [n, 2] by Box2D's law ``v' = v_pre (1 - c·dt)`` (SPEC §1), capped if configured."""
        phys = self.physics
        g, dt = np.asarray(phys.gravity, dtype=float), phys.dt
        v_pre = u + g * dt if phys.actuation == "velocity" else self.states[:, 2:] + (u + g) * dt
        v_new = v_pre * (1.0 - phys.damping * dt)
        if phys.speed_cap is not None:
            speed = np.sqrt(np.sum(v_new * v_new, axis=1))
            fast = speed > phys.speed_cap
            v_new[fast] *= (phys.speed_cap / speed[fast])[:, None]
        return v_new

    def _contain(self, p: np.ndarray, v: np.ndarray) -> None:
        """Keep the bodies inside GPS's box: a wall stops the motion into it (inelastic contact).

        Velocity actuation overwrites the velocity every step and moves up to 2 units per step,
        so pymunk's contact impulses would be lost (and thin walls tunnelled); the box is
        therefore enforced on the position directly, the body's radius included.
        """
        (x0, y0), (x1, y1) = WALL_BOX
        clipped = np.clip(p, np.array([x0, y0]) + BODY_RADIUS, np.array([x1, y1]) - BODY_RADIUS)
        hit = clipped != p
        v[hit] = 0.0
        p[:] = clipped
        for i in np.flatnonzero(hit.any(axis=1)):
            self.bodies[i].position = (float(p[i, 0]), float(p[i, 1]))

    def step(self, u: np.ndarray) -> np.ndarray:
        """Apply the (clipped) actions ``u [n, 2]`` for one ``dt``; return the new states [n, 4]."""
        v = self._next_velocity(u)
        for body, vi in zip(self.bodies, v):
            body.velocity = (float(vi[0]), float(vi[1]))
        self.space.step(self.physics.dt)
        p = np.array([tuple(body.position) for body in self.bodies], dtype=float).reshape(-1, 2)
        if self.physics.walls:
            self._contain(p, v)
        self.states = np.concatenate([p, v], axis=1)
        return self.states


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

    Besides gymnasium's one episode at a time, :meth:`reset_batch` and :meth:`step_batch` run
    many in lockstep, each with its own random stream, as :func:`~emgps_casadi.rollouts.sample_rollouts`
    does: the same rollouts (to rounding) at a fraction of the Python overhead per step.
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
        self._bodies = _Bodies(phys, 1)
        self._state = np.zeros(4)
        self._k = 0
        self._batch: _Bodies | None = None
        self._batch_rngs: list[np.random.Generator] = []

    def _initial_state(self, condition: int, rng: np.random.Generator, x0=None) -> np.ndarray:
        """Return a true initial state of ``condition`` (or ``x0``), drawn with ``rng``."""
        if not 0 <= condition < len(self.conditions):
            raise UsageError(f"condition {condition} out of range: the task has {len(self.conditions)} conditions")
        if x0 is not None:
            x = finite_array("x0 [px, py, vx, vy]", np.ravel(x0), shape=(4,))
        else:
            x = sample_gaussian(*self.conditions[condition].moments(), rng)
        noise = self.task.noise
        if noise.mode == "initial" and noise.variance > 0:
            x = x + np.sqrt(noise.variance) * rng.standard_normal(4)
        return x

    def _measurement_noise(self, rngs) -> np.ndarray | None:
        """Return one draw of the measurement noise per random stream [n, 4], or ``None`` without it."""
        noise = self.task.noise
        if noise.mode == "measurement" and noise.variance > 0:
            return np.sqrt(noise.variance) * np.stack([rng.standard_normal(4) for rng in rngs])
        return None

    def _observe(self, states: np.ndarray, rngs) -> np.ndarray:
        noise = self._measurement_noise(rngs)
        return states.copy() if noise is None else states + noise

    def _clipped_action(self, u: np.ndarray) -> np.ndarray:
        lim = self.task.physics.action_limit
        return np.clip(u, -lim, lim)

    # -- gymnasium API ------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        options = {} if options is None else dict(options)
        unknown = set(options) - {"condition", "x0"}
        if unknown:
            raise UsageError(f"unknown reset option(s) {sorted(unknown)}; use 'condition' or 'x0'")
        condition = int(options.get("condition", 0))
        self._bodies.set(self._initial_state(condition, self.np_random, options.get("x0"))[None])
        self._state = self._bodies.states[0].copy()
        self._k = 0
        obs = self._observe(self._state[None], [self.np_random])[0]
        return obs, {"state": self._state.copy(), "condition": condition, "step": 0}

    def step(self, action):
        u = self._clipped_action(finite_array("action", np.ravel(action), shape=(2,)))
        reward = -float(self.cost.value(self._state, u))
        self._state = self._bodies.step(u[None])[0].copy()
        self._k += 1
        truncated = self._k >= self.horizon
        info = {"state": self._state.copy(), "cost": -reward, "step": self._k}
        return self._observe(self._state[None], [self.np_random])[0], reward, False, truncated, info

    # -- many episodes in lockstep ------------------------------------------------------------
    def reset_batch(self, seeds, conditions) -> tuple[np.ndarray, np.ndarray]:
        """Start one episode per ``(seed, condition)``; return the observations and true states [n, 4].

        Episode ``i`` draws from its own generator, seeded as :meth:`reset` seeds ``np_random``
        with ``seeds[i]``, in the same order, so it equals ``reset(seed=seeds[i], options={"condition":
        conditions[i]})`` followed by the same actions through :meth:`step`.
        """
        seeds, conditions = [int(s) for s in seeds], [int(c) for c in conditions]
        if len(seeds) != len(conditions) or not seeds:
            raise UsageError(f"reset_batch needs one condition per seed, got {len(seeds)} seeds and "
                             f"{len(conditions)} conditions")
        self._batch_rngs = [seeding.np_random(s)[0] for s in seeds]
        if self._batch is None or len(self._batch.bodies) != len(seeds):
            self._batch = _Bodies(self.task.physics, len(seeds))
        self._batch.set(np.stack([self._initial_state(c, rng) for c, rng in zip(conditions, self._batch_rngs)]))
        states = self._batch.states.copy()
        return self._observe(states, self._batch_rngs), states

    def step_batch(self, actions) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Apply ``actions [n, 2]`` to the episodes of :meth:`reset_batch`; return the observations
        [n, 4], the rewards [n] (as :meth:`step`'s) and the true states [n, 4]."""
        if self._batch is None:
            raise UsageError("step_batch before reset_batch")
        u = self._clipped_action(finite_array("actions", actions, shape=(len(self._batch.bodies), 2)))
        rewards = -self.cost.value(self._batch.states, u)
        states = self._batch.step(u).copy()
        return self._observe(states, self._batch_rngs), rewards, states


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
