"""Sampling rollouts of a policy on an environment (SPEC §1)."""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Callable, Sequence

import numpy as np

from .files import save_npz
from .errors import UsageError

Policy = Callable[[int, np.ndarray, np.random.Generator], np.ndarray]
"""Any callable ``policy(k, observation, rng) -> action``; a controller or a network policy."""


@dataclass(frozen=True)
class Trajectories:
    """A batch of ``N`` rollouts of horizon ``K`` (time-major within each rollout).

    Attributes
    ----------
    states : [N, K+1, nx]   true states ``x_1 .. x_{K+1}`` (evaluation only)
    observations : [N, K+1, nx]   measured states ``x̃_k`` the learner sees
    actions : [N, K, nu]   the policy's actions ``u_1 .. u_K`` (what the learners fit and the controller planned)
    costs : [N, K]   the task's costs ``ℓ_k(x_k, u_k)`` on the true states and the applied actions
        (the point mass: the quadratic ``Y_k``); a final term ``ℓ_K(x_{K+1})`` counts in the last step
    observed_costs : [N, K]   the paper's observation ``exp(-Y_k)`` (eq. 4), kept for reference;
        the dynamics fit models ``cost_channel_values(costs, …)`` of its settings instead, where
        the one scale β is ``DynamicsSettings.cost_scale`` (SPEC §1, §6)
    condition : [N]   index of the initial-state condition of each rollout
    applied : [N, K, nu]   the actions as the environment applied them (clipped to its action
        space); ``None`` (the default) means the actions themselves
    env_rewards : [N, K]   the environment's own reward per step (``info["env_reward"]`` where the
        environment reports one beside the task's cost, as Reacher-v5's; else its reward);
        ``None`` (the default): not recorded, NaN
    """

    states: np.ndarray
    observations: np.ndarray
    actions: np.ndarray
    costs: np.ndarray
    observed_costs: np.ndarray
    condition: np.ndarray
    applied: np.ndarray | None = None
    env_rewards: np.ndarray | None = None

    def __post_init__(self):
        if self.applied is None:
            object.__setattr__(self, "applied", self.actions)
        if self.env_rewards is None:
            object.__setattr__(self, "env_rewards", np.full(np.shape(self.costs), np.nan))
        N, K1, nx = np.shape(self.states)
        K = K1 - 1
        expected = {
            "observations": (N, K1, nx),
            "actions": (N, K, np.shape(self.actions)[-1]),
            "costs": (N, K),
            "observed_costs": (N, K),
            "condition": (N,),
            "applied": (N, K, np.shape(self.actions)[-1]),
            "env_rewards": (N, K),
        }
        for name, shape in expected.items():
            if np.shape(getattr(self, name)) != shape:
                raise UsageError(f"Trajectories.{name} must have shape {shape}, got {np.shape(getattr(self, name))}")

    @property
    def N(self) -> int:
        return self.states.shape[0]

    @property
    def K(self) -> int:
        return self.actions.shape[1]

    @property
    def nx(self) -> int:
        return self.states.shape[2]

    @property
    def nu(self) -> int:
        return self.actions.shape[2]

    def cost_to_go(self) -> np.ndarray:
        """Return ``Σ_k ℓ_k`` on the true states for each rollout, shape [N]."""
        return self.costs.sum(axis=1)

    def clipped(self) -> np.ndarray:
        """Return how many action components the environment clipped, per rollout [N]."""
        return np.count_nonzero(self.applied != self.actions, axis=(1, 2))

    def select(self, mask) -> "Trajectories":
        """Return the rollouts selected by a boolean mask or index array."""
        return Trajectories(**{f.name: getattr(self, f.name)[mask] for f in fields(self)})

    @staticmethod
    def concatenate(batches: Sequence["Trajectories"]) -> "Trajectories":
        """Stack several batches of equal horizon into one."""
        return Trajectories(
            **{f.name: np.concatenate([getattr(b, f.name) for b in batches]) for f in fields(Trajectories)}
        )

    def save(self, path) -> None:
        """Write the arrays to an ``.npz`` file (atomically: temp file, then rename)."""
        save_npz(path, **{f.name: getattr(self, f.name) for f in fields(self)})

    @classmethod
    def load(cls, path) -> "Trajectories":
        with np.load(path) as data:
            # files written before ``applied`` existed hold the actions only
            return cls(**{f.name: data[f.name] for f in fields(cls) if f.name in data})


def drop_nonfinite(trajectories: Trajectories, min_left: int = 2) -> tuple[Trajectories, str | None]:
    """Return ``(the rollouts whose states, observations, actions and costs are all finite, an event or None)``.

    A controller that drives the simulator to overflow gives infinite states with finite
    actions; a loop fits on the other rollouts and records the event (which rollouts it
    dropped). Fewer than ``min_left`` left is a ``FloatingPointError`` naming the condition(s).
    """
    t = trajectories
    ok = (np.all(np.isfinite(t.states), axis=(1, 2)) & np.all(np.isfinite(t.observations), axis=(1, 2))
          & np.all(np.isfinite(t.actions), axis=(1, 2)) & np.all(np.isfinite(t.costs), axis=1))
    dropped = [int(i) for i in np.flatnonzero(~ok)]
    if not dropped:
        return t, None
    where = "condition" + ("s " if len(set(t.condition.tolist())) > 1 else " ") + \
        ", ".join(str(c) for c in sorted(set(t.condition.tolist())))
    if int(ok.sum()) < min_left:
        raise FloatingPointError(f"{where}: {len(dropped)} of {t.N} rollouts have non-finite states or costs; "
                                 f"fewer than {min_left} are left")
    return t.select(ok), (f"rollouts-dropped: {len(dropped)} of {t.N} rollouts had non-finite states or costs "
                          f"(rollouts {dropped}, {where}); used the other {int(ok.sum())}")


def sample_rollouts(
    env,
    policy: Policy,
    conditions: Sequence[int] | int,
    n_per_condition: int,
    seed: int | None = None,
    cost=None,
) -> Trajectories:
    """Return ``n_per_condition`` rollouts of ``policy`` from each condition in ``conditions``.

    The policy sees only the measured state (``obs``); the true state comes from
    ``info["state"]``. One seed drives the environment (initial states, measurement noise)
    and the policy's exploration noise, so the result is reproducible. Each rollout has its own
    seeds, so an environment with ``reset_batch`` / ``step_batch`` (the point mass) runs them all in
    lockstep, and any other one at a time through gymnasium's ``reset`` / ``step``, with the same
    rollouts (to rounding: the policy's products are taken over the batch).

    Parameters
    ----------
    env : PointMass (or any env with ``conditions``, ``horizon``, ``info["state"]`` and ``cost``, or
        ``condition_cost(c)`` where each condition has its own, e.g. a target)
    policy : callable ``policy(k, obs, rng) -> action``
    conditions : condition indices, or an int ``C`` meaning ``range(C)``
    n_per_condition : rollouts per condition
    seed : seed of the whole batch
    cost : cost to record (``stage_costs(states, actions)``, e.g. a :class:`QuadraticCost`), for
        every condition; defaults to the environment's
    """
    if isinstance(conditions, (int, np.integer)):
        conditions = range(int(conditions))
    conditions = list(conditions)
    if n_per_condition < 1:
        raise UsageError(f"n_per_condition must be at least 1, got {n_per_condition}")
    env = getattr(env, "unwrapped", env)
    K = env.horizon
    low, high = getattr(env.action_space, "low", None), getattr(env.action_space, "high", None)
    root = np.random.SeedSequence(seed)
    # rollout i: its environment's seed and its policy's generator, whichever way it is run
    seeds = [ss.generate_state(2) for ss in root.spawn(len(conditions) * n_per_condition)]
    cond_idx = np.repeat(np.asarray(conditions, dtype=int), n_per_condition)
    env_seeds, rngs = [int(s[0]) for s in seeds], [np.random.default_rng(int(s[1])) for s in seeds]
    run = _lockstep if runs_in_lockstep(env) else _one_by_one
    states, obs_all, actions, rewards = run(env, policy, K, env_seeds, rngs, cond_idx)
    applied = actions if low is None else np.clip(actions, low, high)
    Y = np.empty(actions.shape[:2])
    for c in conditions:
        rows = cond_idx == c
        Y[rows] = condition_cost(env, c, cost).stage_costs(states[rows], applied[rows])
    return Trajectories(
        states=states,
        observations=np.asarray(obs_all),
        actions=actions,
        costs=Y,
        observed_costs=np.exp(-Y),
        condition=cond_idx,
        applied=applied,
        env_rewards=rewards,
    )


def runs_in_lockstep(env) -> bool:
    """Whether :func:`sample_rollouts` runs ``env``'s episodes in lockstep (``reset_batch`` / ``step_batch``).

    Only where those are the batch form of the ``reset`` and ``step`` in use: each defined by the
    class that defines its one-episode twin or by a subclass of it, and none replaced on the
    instance. A subclass or an instance that changes ``step`` alone (a system of one's own built on
    the point mass) is run one episode at a time, through its own ``step``.
    """
    if not callable(getattr(env, "reset_batch", None)) or not callable(getattr(env, "step_batch", None)):
        return False
    if any(name in vars(env) for name in ("reset", "step", "reset_batch", "step_batch")):
        return False

    def owner(name):
        return next((cls for cls in type(env).__mro__ if name in vars(cls)), None)

    return issubclass(owner("step_batch"), owner("step")) and issubclass(owner("reset_batch"), owner("reset"))


def batch_actions(policy, k: int, obs: np.ndarray, rngs) -> np.ndarray:
    """Return the actions [n, nu] of ``policy`` at step ``k`` for the observations ``obs [n, nx]``,
    row ``i`` drawn with ``rngs[i]``: the policy's ``act_batch`` where it has one (one product for
    all rows), else one call per row."""
    act = getattr(policy, "act_batch", None)
    if act is not None:
        return np.asarray(act(k, obs, rngs), dtype=float)
    return np.stack([np.asarray(policy(k, o, rng), dtype=float).reshape(-1) for o, rng in zip(obs, rngs)])


def _check_actions(u: np.ndarray, k: int, conditions) -> None:
    bad = ~np.all(np.isfinite(u), axis=-1)
    if np.any(bad):
        c = sorted(set(np.asarray(conditions)[np.atleast_1d(bad)].tolist()))
        raise FloatingPointError(f"policy returned a non-finite action at step {k} (condition "
                                 f"{', '.join(map(str, c))})")


def _lockstep(env, policy, K, env_seeds, rngs, conditions):
    """All rollouts at once: the environment's ``reset_batch`` / ``step_batch`` (each rollout its
    own random stream, as :meth:`~emgps_casadi.envs.PointMass.reset_batch` documents) and the
    policy's :func:`batch_actions`."""
    obs, x = env.reset_batch(env_seeds, conditions)
    obs_all, states, actions, rewards = [obs], [x], [], []
    for k in range(K):
        u = batch_actions(policy, k, obs, rngs)
        if u.shape != (len(rngs), env.action_space.shape[0]):
            raise UsageError(f"the policy's act_batch returned shape {u.shape} at step {k}, expected "
                             f"{(len(rngs), env.action_space.shape[0])}")
        _check_actions(u, k, conditions)
        obs, reward, x = env.step_batch(u)
        obs_all.append(obs), states.append(x), actions.append(u), rewards.append(reward)
    return (np.stack(states, axis=1), np.stack(obs_all, axis=1), np.stack(actions, axis=1),
            np.stack(rewards, axis=1).astype(float))


def _one_by_one(env, policy, K, env_seeds, rngs, conditions):
    """Each rollout in turn through gymnasium's ``reset`` and ``step``."""
    states, obs_all, actions, rewards = [], [], [], []
    for env_seed, rng, c in zip(env_seeds, rngs, conditions):
        obs, info = env.reset(seed=env_seed, options={"condition": int(c)})
        xs, os_, us, rs = [info["state"]], [obs], [], []
        for k in range(K):
            u = np.asarray(policy(k, obs, rng), dtype=float).reshape(-1)
            _check_actions(u, k, [c])
            obs, reward, terminated, truncated, info = env.step(u)
            if terminated and k < K - 1:
                # time-varying controllers and the fitted models need every rollout K steps long
                raise UsageError(f"the environment terminated at step {k + 1} of {K} (condition {c}); the "
                                 "learners need fixed-horizon rollouts: turn the environment's termination off")
            us.append(u)
            rs.append(float(info.get("env_reward", reward)))
            xs.append(info["state"])
            os_.append(obs)
        states.append(xs), obs_all.append(os_), actions.append(us), rewards.append(rs)
    return np.asarray(states), np.asarray(obs_all), np.asarray(actions), np.asarray(rewards, dtype=float)


def condition_cost(env, c: int, cost=None):
    """Return the cost rollouts from condition ``c`` record: ``cost``, else the environment's ``condition_cost(c)`` or ``cost``."""
    if cost is not None:
        return cost
    env = getattr(env, "unwrapped", env)
    if hasattr(env, "condition_cost"):
        return env.condition_cost(c)
    return env.cost
