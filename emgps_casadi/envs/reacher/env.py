"""MuJoCo's Reacher-v5 as a system with a true state, measurements and conditions (SPEC §12).

The simulator is gymnasium's own ``Reacher-v5`` (its model, its RK4 steps of 0.01 s, two per
environment step, ``dt = 0.02``). On top of it:

- the state is ``x = [q1, q2, q̇1, q̇2] = [qpos[:2], qvel[:2]]`` (true, for evaluation only,
  in ``info["state"]``); the learner observes ``x̃ = x + ε``, ``ε ~ N(0, ϖ I)`` (SPEC §1's
  measurement model; ``noise_mode="initial"`` perturbs the start instead, as the point mass);
- a rollout starts from a :class:`ReacherCondition` (arm state and target set through the
  simulator's qpos/qvel) instead of ``reset``'s random draw, which stays available;
- torques are clipped to the actuators' ``ctrlrange`` ([−1, 1]); the clipped components and
  elbow-limit contacts are counted per step;
- the reward is ``−ℓ(x_k, u_k; t)`` (:mod:`.cost`), and Reacher-v5's own reward
  (``−‖p_{k+1} − t‖ − ‖u_k‖²``) is reported beside it in ``info["env_reward"]``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import gymnasium as gym
import mujoco
import numpy as np

from ...errors import UsageError, check_nonnegative, finite_array
from .condition import ReacherCondition
from .cost import ReacherCost
from .model import ARM_JOINTS, ENV_ID, TARGET_BODY, fingertip, geometry_from_model

NOISE_MODES = ("measurement", "initial")
LIMIT_TOLERANCE = 1e-3
"""|q2| within this of the elbow's range counts as a limit contact, beside the solver's own flag."""


def _as_condition(value, geometry) -> ReacherCondition:
    if isinstance(value, ReacherCondition):
        return value
    if isinstance(value, Mapping):
        unknown = set(value) - {"q0", "qdot0", "target"}
        if unknown:
            raise UsageError(f"condition: unknown key(s) {sorted(unknown)}; use 'q0', 'qdot0', 'target'")
        return ReacherCondition(geometry=geometry, **value)
    raise UsageError(f"condition must be a ReacherCondition or a mapping with q0, target, got {value!r}")


class Reacher(gym.Env):
    """The two-link arm of gymnasium's ``Reacher-v5``, measured with Gaussian noise.

    Parameters
    ----------
    conditions : training/test conditions, ``ReacherCondition``s or mappings
        ``{"q0", "target", "qdot0"}``; ``reset(options={"condition": i})`` starts from the i-th.
    noise : the measurement noise variance ϖ (``x̃ = x + N(0, ϖ I)``).
    noise_mode : ``"measurement"`` (every observation) or ``"initial"`` (the true start only).
    horizon : steps per episode (Reacher-v5's 50).
    cost : the :class:`ReacherCost` behind the reward and ``info["cost"]``; SPEC §12's by default.
    seed : seeds the measurement noise and the simulator's own draw until ``reset(seed=...)``.
    initial_covs : per condition, the covariance ``[4, 4]`` of the initial state around the
        condition's ``x0`` (a task's ``x_1 ~ N(mean, cov)``); ``None``: every start is exact.

    ``reset(options=...)`` takes ``{"condition": i or ReacherCondition}``, or
    ``{"x0": [q1, q2, q̇1, q̇2], "target": [tx, ty]}``; no options keep Reacher-v5's random draw.
    """

    metadata = {"render_modes": ["human", "rgb_array", "depth_array"]}

    def __init__(self, conditions: Sequence = (), *, noise: float = 0.0, noise_mode: str = "measurement",
                 horizon: int = 50, cost: ReacherCost | None = None, seed: int | None = None,
                 render_mode: str | None = None, initial_covs: Sequence | None = None):
        check_nonnegative("noise", noise)
        if noise_mode not in NOISE_MODES:
            raise UsageError(f"noise_mode: unknown value {noise_mode!r} (choose from {', '.join(NOISE_MODES)})")
        if int(horizon) != horizon or horizon < 1:
            raise UsageError(f"horizon: must be a positive integer, got {horizon!r}")
        self.sim = gym.make(ENV_ID, render_mode=render_mode).unwrapped
        self.model, self.data = self.sim.model, self.sim.data
        self.geometry = geometry_from_model(self.model)
        self.cost = ReacherCost(geometry=self.geometry) if cost is None else cost
        self.noise, self.noise_mode, self.horizon = float(noise), noise_mode, int(horizon)
        self.render_mode = render_mode
        self.dt = float(self.sim.dt)
        self.conditions = [_as_condition(c, self.geometry) for c in conditions]
        self._initial_chols = self._chols(initial_covs)
        lo, hi = self.model.actuator_ctrlrange[:, 0].copy(), self.model.actuator_ctrlrange[:, 1].copy()
        self._ctrl_lo, self._ctrl_hi = lo, hi
        self.action_space = gym.spaces.Box(lo, hi, dtype=np.float64)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, shape=(4,), dtype=np.float64)
        J = mujoco.mjtObj.mjOBJ_JOINT
        self._arm_joints = tuple(int(mujoco.mj_name2id(self.model, J, n)) for n in ARM_JOINTS)
        self._target_body = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_BODY, TARGET_BODY)
        self._state = np.zeros(4)
        self._target = np.zeros(2)
        self._k = 0
        self.episode_clipped = 0
        self.episode_limit_steps = 0
        if seed is not None:
            self._seed(seed)

    def _chols(self, covs):
        if covs is None:
            return [None] * len(self.conditions)
        if len(covs) != len(self.conditions):
            raise UsageError(f"initial_covs: {len(covs)} covariances for {len(self.conditions)} conditions")
        out = []
        for i, P in enumerate(covs):
            P = finite_array(f"initial_covs[{i}]", P, shape=(4, 4))
            if not np.allclose(P, P.T):
                raise UsageError(f"initial_covs[{i}]: must be symmetric")
            w, V = np.linalg.eigh(P)
            if w.min() < -1e-12 * max(1.0, w.max()):
                raise UsageError(f"initial_covs[{i}]: must be positive semidefinite (smallest eigenvalue {w.min():g})")
            out.append(None if w.max() <= 0 else V * np.sqrt(np.maximum(w, 0.0)))
        return out

    def condition_cost(self, c: int, hessian: str = "gauss-newton"):
        """The cost of condition ``c`` (its target bound), as the rollouts record it (:meth:`ReacherCost.for_target`)."""
        return self.cost.for_target(self.conditions[int(c)].target, hessian)

    # -- seeding and the simulator's state --------------------------------------------------
    def _seed(self, seed: int) -> None:
        # two streams from one seed, so the noise and Reacher-v5's draw are not the same numbers
        noise_seed, sim_seed = np.random.SeedSequence(int(seed)).generate_state(2)
        self._np_random, _ = gym.utils.seeding.np_random(int(noise_seed))
        self._np_random_seed = int(seed)
        self.sim.np_random, _ = gym.utils.seeding.np_random(int(sim_seed))

    def _read_state(self) -> np.ndarray:
        return np.concatenate([self.data.qpos[:2], self.data.qvel[:2]]).astype(float)

    def _place(self, x0: np.ndarray, target: np.ndarray) -> None:
        """Set the arm's state and the target through the simulator (SPEC §12), then mj_forward."""
        qpos = np.concatenate([x0[:2], self.geometry.target_qpos(target)])
        qvel = np.concatenate([x0[2:], np.zeros(2)])  # the target does not move
        self.sim.set_state(qpos, qvel)

    def _observe(self, x: np.ndarray) -> np.ndarray:
        if self.noise_mode == "measurement" and self.noise > 0:
            return x + np.sqrt(self.noise) * self.np_random.standard_normal(4)
        return x.copy()

    def _limit_contact(self) -> bool:
        """Whether the elbow touches its range: a joint-limit row in the solver, or |q2| at the range."""
        d = self.data
        lo, hi = self.geometry.elbow_range
        q2 = d.qpos[1]
        if q2 <= lo + LIMIT_TOLERANCE or q2 >= hi - LIMIT_TOLERANCE:
            return True
        # a limit row left by MuJoCo's last evaluation (its final RK4 stage) counts too
        limit = mujoco.mjtConstraint.mjCNSTR_LIMIT_JOINT
        return any(d.efc_type[i] == limit and d.efc_id[i] in self._arm_joints for i in range(d.nefc))

    def _info(self, **extra) -> dict:
        return {"state": self._state.copy(), "target": self._target.copy(),
                "fingertip": fingertip(self._state, self.geometry), "step": self._k, **extra}

    @property
    def state(self) -> np.ndarray:
        """The true state ``[q1, q2, q̇1, q̇2]`` (evaluation only)."""
        return self._state.copy()

    @property
    def target(self) -> np.ndarray:
        return self._target.copy()

    # -- gymnasium API ----------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        if seed is not None:
            self._seed(seed)
        super().reset()
        options = {} if options is None else dict(options)
        unknown = set(options) - {"condition", "x0", "target"}
        if unknown:
            raise UsageError(f"unknown reset option(s) {sorted(unknown)}; use 'condition', or 'x0' and 'target'")
        self.sim.reset()  # Reacher-v5's own draw (also resets MuJoCo's data)
        index = None
        if "condition" in options:
            if "x0" in options or "target" in options:
                raise UsageError("reset: give either 'condition' or 'x0' and 'target', not both")
            c = options["condition"]
            if isinstance(c, (int, np.integer)):
                if not 0 <= c < len(self.conditions):
                    raise UsageError(f"condition {c} out of range: the environment has "
                                     f"{len(self.conditions)} conditions")
                index, c = int(c), self.conditions[int(c)]
            cond = _as_condition(c, self.geometry)
        elif "x0" in options or "target" in options:
            if "x0" not in options or "target" not in options:
                raise UsageError("reset: 'x0' and 'target' go together")
            x0 = finite_array("x0 [q1, q2, q̇1, q̇2]", np.ravel(options["x0"]), shape=(4,))
            cond = ReacherCondition(q0=x0[:2], qdot0=x0[2:], target=options["target"], geometry=self.geometry)
        else:
            cond = None
        if cond is not None:
            x0 = cond.x0
            if index is not None and self._initial_chols[index] is not None:
                x0 = x0 + self._initial_chols[index] @ self.np_random.standard_normal(4)
            if self.noise_mode == "initial" and self.noise > 0:
                x0 = x0 + np.sqrt(self.noise) * self.np_random.standard_normal(4)
            self._place(x0, cond.target)
        self._target = self.data.xpos[self._target_body, :2].astype(float)
        self._state = self._read_state()
        self._k = 0
        self.episode_clipped = 0
        self.episode_limit_steps = 0
        return self._observe(self._state), self._info(condition=index)

    def step(self, action):
        raw = finite_array("action", action, shape=(2,))
        u = np.clip(raw, self._ctrl_lo, self._ctrl_hi)
        clipped = int(np.count_nonzero(u != raw))
        cost = self.cost.running(self._state, u, self._target)
        # the clipped torque goes in, so Reacher-v5's control reward sees what was applied
        _, env_reward, _, _, sim_info = self.sim.step(u)
        self._state = self._read_state()
        self._k += 1
        limit = self._limit_contact()
        self.episode_clipped += clipped
        self.episode_limit_steps += int(limit)
        truncated = self._k >= self.horizon
        extra = {"cost": cost, "env_reward": float(env_reward), "reward_dist": float(sim_info["reward_dist"]),
                 "reward_ctrl": float(sim_info["reward_ctrl"]), "clipped": clipped, "joint_limit": limit}
        if truncated:
            extra["final_cost"] = self.cost.final(self._state, self._target)
        return self._observe(self._state), -cost, False, truncated, self._info(**extra)

    def render(self):
        return self.sim.render()

    def close(self):
        self.sim.close()
