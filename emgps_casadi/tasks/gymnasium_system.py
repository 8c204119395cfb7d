"""Any gymnasium environment behind the task protocol (SPEC §12): bring a system in a few lines.

The learners need more of an environment than gymnasium promises: the true state beside the
measurement, starts from the task's conditions, fixed-horizon rollouts and the task's cost.
:class:`MeasuredEnv` adds them to an existing environment:

- the true state ``x`` is read by a function ``get_state(env)`` and set by ``set_state(env, x)``
  (:func:`mujoco_get_state`, :func:`mujoco_set_state` for the MuJoCo environments: ``qpos, qvel``);
  it is ``info["state"]``, and the learner observes ``x̃ = x + N(0, ϖ I)`` drawn from the
  wrapper's own seeded generator (``noise_mode="initial"``: the start is perturbed instead);
- ``reset(options={"condition": c})`` starts from ``x_1 ~ N(mean_c, cov_c)``;
- the wrapped environment's termination is recorded, never obeyed (``info["env_terminated"]``,
  ``info["env_terminated_at"]``): time-varying controllers and the fitted models need every
  rollout ``K`` steps long; the episode is truncated at ``K``;
- actions are clipped to the wrapped environment's action space before they go in;
- the reward is ``−ℓ(x_k, u_k)`` of the task's cost (the final term counts in the last step, as
  in :class:`~emgps_casadi.rollouts.Trajectories`); the wrapped environment's own reward is
  ``info["env_reward"]``.

:class:`GymnasiumSystem` is the :class:`~emgps_casadi.tasks.System` around it: a subclass names
``name, nx, nu`` and gives :meth:`~GymnasiumSystem.make_wrapped`, :meth:`~System.cost` and
:meth:`~System.success_test` (:class:`StateSuccessTest` for a state near a target);
``notebooks/04_your_system.ipynb`` builds one for ``InvertedPendulum-v5``.
"""

from __future__ import annotations

from abc import abstractmethod
from collections.abc import Callable, Sequence

import gymnasium as gym
import numpy as np

from ..config import NOISE_MODES
from ..controllers import LinearGaussianController
from ..errors import UsageError, check_nonnegative, check_positive, finite_array
from .protocol import System

__all__ = ["GymnasiumSystem", "MeasuredEnv", "StateSuccessTest", "mujoco_get_state", "mujoco_set_state"]


# -- MuJoCo's state ----------------------------------------------------------------------------


def _mujoco_data(env, who: str):
    data = getattr(getattr(env, "unwrapped", env), "data", None)
    if data is None or not hasattr(data, "qpos") or not hasattr(data, "qvel"):
        raise UsageError(f"{who}: {type(getattr(env, 'unwrapped', env)).__name__} has no MuJoCo data "
                         "(env.unwrapped.data.qpos, qvel); give get_state and set_state of its own state")
    return data


def mujoco_get_state(env) -> np.ndarray:
    """Return a MuJoCo environment's full state ``[qpos, qvel]`` (a copy: the simulator reuses its arrays)."""
    data = _mujoco_data(env, "mujoco_get_state")
    return np.concatenate([data.qpos, data.qvel]).astype(float)


def mujoco_set_state(env, x) -> None:
    """Set a MuJoCo environment's state ``[qpos, qvel]`` through its own ``set_state`` (which runs ``mj_forward``)."""
    data = _mujoco_data(env, "mujoco_set_state")
    nq, nv = data.qpos.size, data.qvel.size
    x = np.asarray(x, dtype=float)
    if x.shape != (nq + nv,):
        raise UsageError(f"mujoco_set_state: expected nq + nv = {nq + nv} numbers [qpos, qvel], got shape {x.shape}")
    env.unwrapped.set_state(x[:nq], x[nq:])


# -- the wrapper -------------------------------------------------------------------------------


def _moments(i: int, cond) -> tuple[np.ndarray, np.ndarray | None]:
    """A condition's start: a :class:`~emgps_casadi.config.Condition` (mean, cov) or a state (an exact start)."""
    mean, cov = (cond.mean, cond.cov) if hasattr(cond, "mean") else (cond, None)
    mean = finite_array(f"conditions[{i}].mean", mean, ndim=1)
    if mean.size == 0:
        raise UsageError(f"conditions[{i}].mean: expected a state vector, got an empty one")
    if cov is None:
        return mean, None
    n = mean.size
    P = finite_array(f"conditions[{i}].cov", cov, shape=(n, n))
    if not np.allclose(P, P.T):
        raise UsageError(f"conditions[{i}].cov: must be symmetric")
    w, V = np.linalg.eigh(P)
    if w.min() < -1e-12 * max(1.0, w.max()):
        raise UsageError(f"conditions[{i}].cov: must be positive semidefinite (smallest eigenvalue {w.min():g})")
    return mean, (None if w.max() <= 0 else V * np.sqrt(np.maximum(w, 0.0)))


class MeasuredEnv(gym.Env):
    """A gymnasium environment as the learners sample it: true state, noisy measurement, conditions, fixed horizon.

    Parameters
    ----------
    env : the wrapped gymnasium environment (``gym.make(...)``); its action space must be a Box.
    conditions : the starts ``reset(options={"condition": i})`` draws from: a task's
        :class:`~emgps_casadi.config.Condition`\\ s (``x_1 ~ N(mean, cov)``) or states (exact starts).
    horizon : ``K``, the steps of an episode (truncated there; never terminated before).
    cost_of : ``cost_of(c)`` returns condition ``c``'s cost (``stage_costs(states, actions)``, e.g. a
        :class:`~emgps_casadi.casadi_cost.CasadiCost`); called once per condition.
    get_state, set_state : ``get_state(env) -> x [nx]`` and ``set_state(env, x)`` on the wrapped
        environment; the MuJoCo ``[qpos, qvel]`` by default.
    noise : ϖ, the measurement noise variance (``x̃ = x + N(0, ϖ I)``).
    noise_mode : ``"measurement"`` (every observation) or ``"initial"`` (the true start only).
    seed : seeds the noise and the wrapped environment until ``reset(seed=...)``.

    ``reset(options=...)`` takes ``{"condition": i}``, ``{"x0": x}`` or both (start at ``x``,
    with condition ``i``'s cost); no options keep the wrapped environment's own draw. A start
    without a condition is costed by condition 0's cost.
    """

    def __init__(self, env: gym.Env, conditions: Sequence, *, horizon: int, cost_of: Callable,
                 get_state: Callable = mujoco_get_state, set_state: Callable = mujoco_set_state,
                 noise: float = 0.0, noise_mode: str = "measurement", seed: int | None = None):
        if not isinstance(env, gym.Env):
            raise UsageError(f"env: expected a gymnasium environment, got {type(env).__name__}")
        if not isinstance(env.action_space, gym.spaces.Box):
            raise UsageError(f"env: its action space must be a Box (continuous actions), got {env.action_space}")
        check_nonnegative("noise", noise)
        if noise_mode not in NOISE_MODES:
            raise UsageError(f"noise_mode: unknown value {noise_mode!r} (choose from {', '.join(NOISE_MODES)})")
        if isinstance(horizon, bool) or not isinstance(horizon, (int, np.integer)) or horizon < 1:
            raise UsageError(f"horizon: must be a positive integer, got {horizon!r}")
        for name, f in (("cost_of", cost_of), ("get_state", get_state), ("set_state", set_state)):
            if not callable(f):
                raise UsageError(f"{name}: expected a function, got {type(f).__name__}")
        if isinstance(conditions, (str, bytes)) or not isinstance(conditions, Sequence) or not conditions:
            raise UsageError("conditions: expected a non-empty list of Conditions or initial states")
        starts = [_moments(i, c) for i, c in enumerate(conditions)]
        nx = starts[0][0].size
        for i, (mean, _) in enumerate(starts):
            if mean.size != nx:
                raise UsageError(f"conditions[{i}]: {mean.size} state entries, conditions[0] has {nx}")
        self.env = env
        self.conditions = list(conditions)
        self._starts = starts
        self.nx, self.nu = int(nx), int(np.prod(env.action_space.shape))
        self.horizon, self.noise, self.noise_mode = int(horizon), float(noise), noise_mode
        self._cost_of, self._costs = cost_of, {}
        self._get, self._set = get_state, set_state
        self._low = np.asarray(env.action_space.low, dtype=float).reshape(-1)
        self._high = np.asarray(env.action_space.high, dtype=float).reshape(-1)
        self.action_space = gym.spaces.Box(self._low, self._high, dtype=np.float64)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, shape=(self.nx,), dtype=np.float64)
        self.render_mode = getattr(env, "render_mode", None)
        self.task = None
        """The :class:`~emgps_casadi.config.Task` the loops read (set by :meth:`GymnasiumSystem.make_env`)."""
        self._state = None
        self._k = 0
        self.env_terminated_at: int | None = None
        """The first step (1-based) at which the wrapped environment terminated in this episode, or ``None``."""
        if seed is not None:
            self._seed(int(seed))
        self.env.reset(seed=None if seed is None else self._sim_seed)
        self._read()  # get_state must fit the conditions before any rollout

    # -- the system's state ------------------------------------------------------------------
    def _seed(self, seed: int) -> None:
        # two streams from one seed, so the noise and the wrapped environment's draw are not the same numbers
        noise_seed, sim_seed = np.random.SeedSequence(seed).generate_state(2)
        super().reset(seed=int(noise_seed))
        self._sim_seed = int(sim_seed)

    def _read(self) -> np.ndarray:
        x = np.array(self._get(self.env), dtype=float)
        if x.shape != (self.nx,):
            raise UsageError(f"get_state: returned shape {x.shape}, expected ({self.nx},) as the conditions' states")
        return x

    def _place(self, x0: np.ndarray) -> None:
        self._set(self.env, x0)
        self._state = self._read()

    def _observe(self, x: np.ndarray) -> np.ndarray:
        if self.noise_mode == "measurement" and self.noise > 0:
            return x + np.sqrt(self.noise) * self.np_random.standard_normal(self.nx)
        return x.copy()

    def condition_cost(self, c: int):
        """The cost of condition ``c`` as the rollouts record it (``cost_of(c)``, built once)."""
        c = self._index(c)
        if c not in self._costs:
            self._costs[c] = self._cost_of(c)
        return self._costs[c]

    def _index(self, c) -> int:
        if isinstance(c, bool) or not isinstance(c, (int, np.integer)):
            raise UsageError(f"condition: expected an index, got {c!r}")
        if not 0 <= c < len(self.conditions):
            raise UsageError(f"condition {c} out of range: the environment has {len(self.conditions)} conditions")
        return int(c)

    @property
    def state(self) -> np.ndarray:
        """The true state (evaluation only)."""
        return self._read() if self._state is None else self._state.copy()

    # -- gymnasium API ------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        if seed is not None:
            self._seed(int(seed))
        options = {} if options is None else dict(options)
        unknown = sorted(set(options) - {"condition", "x0"})
        if unknown:
            raise UsageError(f"unknown reset option(s) {unknown}; use 'condition' or 'x0'")
        # the wrapped environment's own reset clears its episode (and its simulator's data)
        self.env.reset(seed=None if seed is None else self._sim_seed)
        index, x0 = None, None
        if "condition" in options:
            index = self._index(options["condition"])
            mean, chol = self._starts[index]
            x0 = mean if chol is None else mean + chol @ self.np_random.standard_normal(self.nx)
        if "x0" in options:
            x0 = finite_array("x0", options["x0"], shape=(self.nx,))
        if x0 is not None and self.noise_mode == "initial" and self.noise > 0:
            x0 = x0 + np.sqrt(self.noise) * self.np_random.standard_normal(self.nx)
        if x0 is None:
            self._state = self._read()
        else:
            self._place(x0)
        self._k = 0
        self._condition = index
        self.env_terminated_at = None
        return self._observe(self._state), {"state": self._state.copy(), "step": 0, "condition": index}

    def step(self, action):
        if self._state is None:
            raise UsageError("step: call reset first")
        raw = finite_array("action", action, shape=(self.nu,))
        u = np.clip(raw, self._low, self._high)
        x = self._state
        _, env_reward, env_terminated, env_truncated, env_info = self.env.step(u.reshape(self.env.action_space.shape))
        self._state = self._read()
        self._k += 1
        truncated = self._k >= self.horizon
        if env_terminated and self.env_terminated_at is None:
            self.env_terminated_at = self._k
        cost = self._stage_cost(x, u, self._state, final=truncated)
        info = {"state": self._state.copy(), "step": self._k, "condition": self._condition, "cost": cost,
                "env_reward": float(env_reward), "env_terminated": bool(env_terminated),
                "env_truncated": bool(env_truncated), "env_terminated_at": self.env_terminated_at,
                "clipped": int(np.count_nonzero(u != raw)), "env_info": env_info}
        return self._observe(self._state), -cost, False, truncated, info

    def _stage_cost(self, x, u, x_next, final: bool) -> float:
        """``ℓ(x_k, u_k)``, with ``ℓ_K(x_{K+1})`` at the last step: the cost's own ``stage_costs`` on one or two steps."""
        cost = self.condition_cost(0 if self._condition is None else self._condition)
        if final:
            return float(cost.stage_costs(np.stack([x, x_next]), u[None])[0])
        # the final term counts in a trajectory's last step only: give it a second one
        return float(cost.stage_costs(np.stack([x, x_next, x_next]), np.stack([u, u]))[0])

    def render(self):
        return self.env.render()

    def close(self):
        self.env.close()


# -- the system --------------------------------------------------------------------------------


class GymnasiumSystem(System):
    """A :class:`System` around a gymnasium environment: a subclass gives ``name, nx, nu``,
    :meth:`make_wrapped`, :meth:`cost` and :meth:`success_test`.

    The state is MuJoCo's ``[qpos, qvel]`` unless :meth:`get_state` and :meth:`set_state` say
    otherwise; the drift start is the zero-mean controller unless :meth:`drift_controller` gives
    a better one. The task's conditions, noise and horizon come from its :class:`~emgps_casadi.config.Task`.
    """

    initial_variance = 1e-4
    """EM's starting controller at its noise floor (``chol_floor²``): the fit explores on its own,
    and a user's actions may be bounded tightly."""

    @abstractmethod
    def make_wrapped(self) -> gym.Env:
        """Return the gymnasium environment to wrap (e.g. ``gym.make("InvertedPendulum-v5")``)."""

    def get_state(self, env) -> np.ndarray:
        """Return the wrapped environment's true state ``x [nx]`` (:func:`mujoco_get_state` by default)."""
        return mujoco_get_state(env)

    def set_state(self, env, x) -> None:
        """Set the wrapped environment's state to ``x`` (:func:`mujoco_set_state` by default)."""
        mujoco_set_state(env, x)

    def make_env(self) -> MeasuredEnv:
        t = self.task
        env = MeasuredEnv(self.make_wrapped(), t.conditions, horizon=t.horizon, cost_of=self.cost,
                          get_state=self.get_state, set_state=self.set_state, noise=t.noise.variance,
                          noise_mode=t.noise.mode)
        if (env.nx, env.nu) != (self.nx, self.nu):
            raise UsageError(f"{type(self).__name__}: (nx, nu) = {(self.nx, self.nu)}, its environment's states and "
                             f"actions {(env.nx, env.nu)}")
        env.task = t
        return env

    def drift_controller(self, variance: float, condition: int | None = None) -> LinearGaussianController:
        """The zero-mean controller (no start is known for an arbitrary system); override it with a better one."""
        return LinearGaussianController.constant(self.horizon, self.nx, self.nu, variance=variance)


class StateSuccessTest:
    """Success: state components within ``radius`` of ``target`` at the tested state ``x_K`` (``states[:, K-1]``).

    The tested step is the paper's (:mod:`emgps_casadi.evaluation.success_test`: the last state depends on an
    action no cost sees). ``index`` is one component or several (then the Euclidean distance);
    ``always_within``, if given, also requires every state ``x_1 … x_K`` within that distance of
    the target (e.g. a pole that never fell).
    """

    def __init__(self, index, target, radius: float, always_within: float | None = None):
        self.index = np.atleast_1d(np.asarray(index))
        if self.index.ndim != 1 or self.index.size == 0 or not np.issubdtype(self.index.dtype, np.integer):
            raise UsageError(f"index: expected a state index or a list of them, got {index!r}")
        self.target = finite_array("target", target)
        if self.target.ndim == 0:
            self.target = np.full(self.index.shape, float(self.target))
        if self.target.shape != self.index.shape:
            raise UsageError(f"target: expected {self.index.size} finite numbers (one per index), got {target!r}")
        check_positive("radius", radius)
        check_positive("always_within", always_within, allow_none=True)
        self.radius = float(radius)
        self.always_within = None if always_within is None else float(always_within)

    def _distances(self, traj) -> np.ndarray:
        """Distance to the target of every state ``x_1 … x_K`` [N, K]."""
        if traj.K < 2:
            raise UsageError(f"the success test needs a horizon K >= 2, got K = {traj.K}")
        if self.index.max() >= traj.nx or self.index.min() < -traj.nx:
            raise UsageError(f"index: {self.index.tolist()} out of range for states of {traj.nx} entries")
        return np.linalg.norm(traj.states[:, :traj.K][..., self.index] - self.target, axis=-1)

    def distance(self, traj) -> np.ndarray:
        """Return the true distance to the target at the tested state ``x_K`` [N]."""
        return self._distances(traj)[:, -1]

    def passes(self, traj) -> np.ndarray:
        """Return, per rollout, whether it passes [N] (bool)."""
        d = self._distances(traj)
        ok = d[:, -1] <= self.radius
        if self.always_within is not None:
            ok &= np.all(d <= self.always_within, axis=1)
        return ok
