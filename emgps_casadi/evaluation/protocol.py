"""The evaluation protocol of the paper (§5.3): a test set of starts, 100 experiments, their aggregates (SPEC §10).

A policy is judged on the true noisy system, never by a model's prediction: from each of the
test initial-state distributions (drawn around the training starts) it runs ``n_rollouts``
times on the task's environment (:meth:`~emgps_casadi.tasks.System.make_env`), acting on the measured states, and every
experiment is scored on its *true* states: the cost-to-go ``Σ_k Y_k`` and the paper's success
test (:mod:`emgps_casadi.evaluation.success_test`). The exact-model optimum and the noise-blind LQR, re-solved
for every test distribution, are evaluated the same way (:func:`reference_evaluations`).

Seeding: one seed per test distribution, spawned from the evaluation's seed, drives the
initial states and the measurement noise. Two policies evaluated with the same seed therefore
meet the same initial states and the same noise sequences (common random numbers), so their
difference is measured with less variance than their costs.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from ..config import Condition, Task
from ..tasks import system_of
from .success_test import SuccessTest, tested_state_and_action
from ..rollouts import Policy, Trajectories, sample_rollouts
from ..errors import UsageError, check_nonnegative

TEST_ROLLOUTS = 10
"""Rollouts per test distribution (the paper's 10 each: 100 test experiments over its 10 starts)."""

_TEST_SET_KEYS = ("conditions", "source", "spread", "seed", "held_out")
_EVALUATION_KEYS = ("cost_to_go", "final_position", "final_distance", "success", "action_variance",
                    "distribution", "test_set", "seed")


def _condition_to_dict(c: Condition) -> dict:
    out = {"mean": [float(v) for v in c.mean], "cov": [[float(v) for v in row] for row in c.cov]}
    if c.target is not None:
        out["target"] = [float(v) for v in c.target]
    return out


def _condition_from_dict(d: Mapping) -> Condition:
    target = d.get("target")
    return Condition(mean=tuple(float(v) for v in d["mean"]), cov=tuple(tuple(float(v) for v in row) for row in d["cov"]),
                     target=None if target is None else tuple(float(v) for v in target))


def _check_keys(name: str, data, keys) -> None:
    if not isinstance(data, Mapping):
        raise UsageError(f"{name}: expected a mapping, got {type(data).__name__}")
    missing = [k for k in keys if k not in data]
    unknown = [k for k in data if k not in keys and k != "summary"]
    if missing or unknown:
        raise UsageError(f"{name}: missing keys {missing}, unknown keys {unknown}")


@dataclass(frozen=True)
class TestSet:
    """The test initial-state distributions ``x_1 ~ N(mean_j, cov_j)`` of SPEC §10.

    Attributes
    ----------
    conditions : the test distributions, in the form of :class:`~emgps_casadi.config.Condition`
    source : index of the training condition each test distribution was drawn around (for held-out
        targets: the training condition of the nearest target)
    spread : standard deviation of the position offsets of the means (0 for a task's own test conditions)
    seed : seed of the draw (``None``: not reproducible, or not drawn)
    held_out : the distributions are the task's ``test_conditions`` (held-out targets, SPEC §12): the
        local controllers, each made for one training target, are then judged on the training conditions
    """

    # pytest would otherwise try to collect this class from any test module that imports it
    __test__ = False

    conditions: tuple[Condition, ...]
    source: tuple[int, ...]
    spread: float
    seed: int | None
    held_out: bool = False

    def __post_init__(self):
        conditions = tuple(self.conditions)
        if not conditions or not all(isinstance(c, Condition) for c in conditions):
            raise UsageError("conditions: need a non-empty sequence of Condition")
        nx = len(conditions[0].mean)
        for j, c in enumerate(conditions):
            if len(c.mean) != nx or np.shape(c.cov) != (nx, nx):
                raise UsageError(f"conditions[{j}]: need a mean of {nx} entries and a {nx}x{nx} covariance, "
                                 f"got {len(c.mean)} and {np.shape(c.cov)}")
        source = tuple(int(s) for s in self.source)
        if len(source) != len(conditions) or any(s < 0 for s in source):
            raise UsageError(f"source: need one non-negative training-condition index per test distribution "
                             f"({len(conditions)}), got {self.source!r}")
        check_nonnegative("spread", self.spread)
        object.__setattr__(self, "conditions", conditions)
        object.__setattr__(self, "source", source)
        object.__setattr__(self, "spread", float(self.spread))

    @property
    def n_dists(self) -> int:
        """Number of test distributions."""
        return len(self.conditions)

    @property
    def nx(self) -> int:
        """State dimension of the test distributions."""
        return len(self.conditions[0].mean)

    @property
    def means(self) -> np.ndarray:
        """Return the means of the test distributions, shape [n_dists, nx]."""
        return np.array([c.mean for c in self.conditions], dtype=float)

    def task(self, task: Task) -> Task:
        """Return ``task`` with the test distributions as its conditions (condition ``j`` = test distribution ``j``)."""
        self.check_task(task)
        return dataclasses.replace(task, conditions=self.conditions)

    def check_task(self, task: Task) -> None:
        """Raise ``ValueError`` unless the test distributions live in the state space of ``task``."""
        nx = task.nx
        if self.nx != nx:
            raise UsageError(f"test_set: its distributions have {self.nx} state entries, the task has {nx}")
        if max(self.source) >= len(task.conditions):
            raise UsageError(f"test_set: drawn around training condition {max(self.source)}, "
                             f"the task has {len(task.conditions)} conditions")

    def to_dict(self) -> dict:
        """Return the test set as plain JSON data (round-trips through :meth:`from_dict`)."""
        return {"conditions": [_condition_to_dict(c) for c in self.conditions], "source": list(self.source),
                "spread": self.spread, "seed": self.seed, "held_out": self.held_out}

    @classmethod
    def from_dict(cls, data: Mapping) -> "TestSet":
        """Return the test set written by :meth:`to_dict`."""
        data = {"held_out": False, **data}  # test sets written before held-out targets existed
        _check_keys("test_set", data, _TEST_SET_KEYS)
        conditions = tuple(_condition_from_dict(c) for c in data["conditions"])
        seed = None if data["seed"] is None else int(data["seed"])
        return cls(conditions=conditions, source=tuple(data["source"]), spread=float(data["spread"]), seed=seed,
                   held_out=bool(data["held_out"]))


def make_test_set(task: Task, n_dists: int = 10, spread: float = 0.5, seed: int | None = 0) -> TestSet:
    """Return ``n_dists`` test distributions drawn around the training starts of ``task`` (SPEC §10),
    or the task's own held-out ``test_conditions`` where it has them (SPEC §12; ``n_dists`` and
    ``spread`` are then not used).

    Test distribution ``j`` comes from training condition ``c = j mod C`` (round robin: 5 around
    each of the two starts for ``n_dists = 10``). Its mean is ``s^c`` with ``N(0, spread²)``
    added to the position (the first two entries); the velocity part and the covariance are
    those of the training condition, so only where the mass starts changes.
    """
    if task.test_conditions:
        return held_out_test_set(task)
    if isinstance(n_dists, bool) or not isinstance(n_dists, (int, np.integer)) or n_dists < 1:
        raise UsageError(f"n_dists: must be a positive integer, got {n_dists!r}")
    check_nonnegative("spread", spread)
    if task.nx < 2:
        raise UsageError("task: the test set perturbs the position, the first two state entries")
    rng = np.random.default_rng(seed)
    offsets = rng.normal(0.0, float(spread), size=(int(n_dists), 2))
    conditions, source = [], []
    for j in range(int(n_dists)):
        c = j % len(task.conditions)
        mean = task.condition_mean(c).copy()
        mean[:2] += offsets[j]
        conditions.append(Condition(mean=tuple(float(v) for v in mean), cov=task.conditions[c].cov))
        source.append(c)
    return TestSet(conditions=tuple(conditions), source=tuple(source), spread=float(spread),
                   seed=None if seed is None else int(seed))


def held_out_test_set(task: Task) -> TestSet:
    """Return the task's ``test_conditions`` as a test set; each one's ``source`` is the training
    condition whose target (else whose mean start) is nearest."""
    if not task.test_conditions:
        raise UsageError(f"task {task.name!r} has no test_conditions")

    def key(c: Condition) -> np.ndarray:
        return np.asarray(c.target if c.target is not None else c.mean, dtype=float)

    train = np.stack([key(c) for c in task.conditions])
    source = tuple(int(np.argmin(np.linalg.norm(train - key(c), axis=1))) for c in task.test_conditions)
    return TestSet(conditions=task.test_conditions, source=source, spread=0.0, seed=None, held_out=True)


def training_test_set(task: Task) -> TestSet:
    """Return the task's training conditions as a test set (where a local controller of each is judged)."""
    return TestSet(conditions=task.conditions, source=tuple(range(len(task.conditions))), spread=0.0, seed=None)


def per_rollout_action_variance(actions: np.ndarray, distribution: np.ndarray) -> np.ndarray:
    """Return each experiment's share of the across-rollout action variance, shape [N].

    For the ``n_j`` rollouts of test distribution ``j`` it is
    ``n_j/(n_j − 1) · mean_{k,d} (u_{n,k,d} − ū_{j,k,d})²``, where ``ū_j`` is the mean action of
    that distribution at step ``k``: its mean over the rollouts of ``j`` is the unbiased
    per-step variance of the actions across those rollouts, averaged over steps and action
    dimensions. ``NaN`` where a distribution has a single rollout (no spread to measure).
    """
    actions = np.asarray(actions, dtype=float)
    distribution = np.asarray(distribution)
    out = np.full(actions.shape[0], np.nan)
    for j in np.unique(distribution):
        idx = np.flatnonzero(distribution == j)
        if idx.size < 2:
            continue
        dev = actions[idx] - actions[idx].mean(axis=0)
        out[idx] = idx.size / (idx.size - 1) * np.mean(dev**2, axis=(1, 2))
    return out


@dataclass(frozen=True, eq=False)  # arrays have no single truth value; compare the fields instead
class Evaluation:
    """The experiments of one policy on a test set, scored on the true states (SPEC §10).

    Attributes
    ----------
    cost_to_go : [N]   ``Σ_k Y_k`` on the true states
    final_position : [N, 2]   true position ``x_K`` of the success test (``states[:, K-1, :2]``)
    final_distance : [N]   ``|p_K − p*|``
    success : [N]   the paper's success test (bool)
    action_variance : [N]   share of the across-rollout action variance
        (:func:`per_rollout_action_variance`; ``NaN`` for a distribution with one rollout)
    distribution : [N]   index of the test distribution of each experiment
    test_set : the test set (``None`` when unknown)
    seed : the evaluation's seed
    trajectories : the rollouts, kept for the figures; not written to JSON
    """

    cost_to_go: np.ndarray
    final_position: np.ndarray
    final_distance: np.ndarray
    success: np.ndarray
    action_variance: np.ndarray
    distribution: np.ndarray
    test_set: TestSet | None = None
    seed: int | None = None
    trajectories: Trajectories | None = field(default=None, compare=False, repr=False)

    def __post_init__(self):
        arrays = {
            "cost_to_go": np.asarray(self.cost_to_go, dtype=float),
            "final_position": np.asarray(self.final_position, dtype=float),
            "final_distance": np.asarray(self.final_distance, dtype=float),
            "success": np.asarray(self.success, dtype=bool),
            "action_variance": np.asarray(self.action_variance, dtype=float),
            "distribution": np.asarray(self.distribution, dtype=int),
        }
        N = arrays["cost_to_go"].shape[0] if arrays["cost_to_go"].ndim == 1 else -1
        if N < 1:
            raise UsageError(f"cost_to_go: need a non-empty vector, got shape {arrays['cost_to_go'].shape}")
        for name, arr in arrays.items():
            shape = (N, 2) if name == "final_position" else (N,)
            if arr.shape != shape:
                raise UsageError(f"{name}: must have shape {shape}, got {arr.shape}")
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)
        if self.trajectories is not None and self.trajectories.N != N:
            raise UsageError(f"trajectories: {self.trajectories.N} rollouts for {N} experiments")

    @classmethod
    def from_trajectories(cls, traj: Trajectories, test: SuccessTest | None = None,
                          test_set: TestSet | None = None, seed: int | None = None) -> "Evaluation":
        """Return the evaluation of rollouts whose ``condition`` is the test distribution of each experiment."""
        x_K, _ = tested_state_and_action(traj)
        test = SuccessTest() if test is None else test
        return cls(cost_to_go=traj.cost_to_go(), final_position=x_K, final_distance=test.distance(traj),
                   success=test.passes(traj), action_variance=per_rollout_action_variance(traj.actions,
                                                                                            traj.condition),
                   distribution=traj.condition, test_set=test_set, seed=seed, trajectories=traj)

    @property
    def n_experiments(self) -> int:
        """Number of experiments ``N``."""
        return self.cost_to_go.shape[0]

    def summary(self) -> dict:
        """Return the aggregates over the experiments as plain floats and ints.

        ``success`` (count), ``n_experiments``, ``success_rate``, the cost-to-go's ``cost_mean``,
        ``cost_se`` (standard error), ``cost_median``, ``cost_q1``, ``cost_q3`` (linear-interpolation
        percentiles), ``final_distance_mean`` and ``action_var``.

        ``action_var`` is the mean over experiments and steps of the per-step variance of the
        actions across the rollouts of the same test distribution, averaged over the action
        dimensions (``None`` when no distribution has two rollouts).
        """
        # action_var measures how noisy the policy is, the paper's claim for EM-GPS (SPEC §10):
        # across rollouts of one start the actions differ only through the policy's own
        # exploration, the measurement noise its gains amplify and the initial-state spread.
        # The variance over the steps of one rollout would measure the action profile instead
        # (large early, about 0 at the target), and across starts it would mix in their means.
        n = self.n_experiments
        q1, med, q3 = np.percentile(self.cost_to_go, [25, 50, 75])
        var = self.action_variance[np.isfinite(self.action_variance)]
        return {
            "success": int(self.success.sum()),
            "n_experiments": int(n),
            "success_rate": float(self.success.mean()),
            "cost_mean": float(self.cost_to_go.mean()),
            "cost_se": float(self.cost_to_go.std(ddof=1) / np.sqrt(n)) if n > 1 else 0.0,
            "cost_median": float(med),
            "cost_q1": float(q1),
            "cost_q3": float(q3),
            "final_distance_mean": float(self.final_distance.mean()),
            "action_var": float(var.mean()) if var.size else None,
        }

    def to_dict(self) -> dict:
        """Return the experiments, the test set and :meth:`summary` as plain JSON data (no trajectories)."""
        return {
            "cost_to_go": self.cost_to_go.tolist(),
            "final_position": self.final_position.tolist(),
            "final_distance": self.final_distance.tolist(),
            "success": self.success.tolist(),
            # NaN is not JSON: a distribution with one rollout has no across-rollout variance
            "action_variance": [float(v) if np.isfinite(v) else None for v in self.action_variance],
            "distribution": self.distribution.tolist(),
            "test_set": None if self.test_set is None else self.test_set.to_dict(),
            "seed": self.seed,
            "summary": self.summary(),
        }

    @classmethod
    def from_dict(cls, data: Mapping) -> "Evaluation":
        """Return the evaluation written by :meth:`to_dict` (without trajectories)."""
        _check_keys("evaluation", data, _EVALUATION_KEYS)
        arrays = {k: data[k] for k in _EVALUATION_KEYS[:6]}
        arrays["action_variance"] = [np.nan if v is None else v for v in arrays["action_variance"]]
        test_set = None if data["test_set"] is None else TestSet.from_dict(data["test_set"])
        return cls(**arrays, test_set=test_set, seed=data["seed"])


def _policies_per_distribution(policy, n_dists: int) -> list:
    """Return one policy per test distribution from a policy, a sequence or a mapping of them."""
    if callable(policy):
        return [policy] * n_dists
    if isinstance(policy, Mapping):
        missing = [j for j in range(n_dists) if j not in policy]
        if missing:
            raise UsageError(f"policy: the mapping has no policy for test distributions {missing}")
        out = [policy[j] for j in range(n_dists)]
    elif isinstance(policy, Sequence) and not isinstance(policy, (str, bytes)):
        if len(policy) != n_dists:
            raise UsageError(f"policy: need one policy per test distribution ({n_dists}), got {len(policy)}")
        out = list(policy)
    else:
        raise UsageError(f"policy: expected a callable policy(k, observation, rng) or a sequence or mapping of them, "
                         f"got {type(policy).__name__}")
    for j, p in enumerate(out):
        if not callable(p):
            raise UsageError(f"policy: the policy of test distribution {j} is not callable ({type(p).__name__})")
    return out


def evaluate_policy(task: Task, policy: Policy | Sequence[Policy] | Mapping[int, Policy], test_set: TestSet,
                    n_rollouts: int = TEST_ROLLOUTS, seed: int | None = 0) -> Evaluation:
    """Return the evaluation of ``policy`` on the true noisy system from every test distribution (SPEC §10).

    Parameters
    ----------
    task : the training task (physics, noise, horizon, cost); its conditions are replaced by the test set's
    policy : a callable ``policy(k, observation, rng) -> action`` acting on the measured states
        (:class:`~emgps_casadi.policy.GaussianMLPPolicy`,
        :class:`~emgps_casadi.controllers.LinearGaussianController`), used for every test
        distribution; or a sequence (or ``{index: policy}`` mapping) of one policy per test
        distribution, such as controllers re-solved for each start
    test_set : the test distributions (:func:`make_test_set`)
    n_rollouts : experiments per test distribution (paper: 10, so 100 in all)
    seed : seed of the evaluation; the same seed gives every policy the same initial states
        and measurement noise
    """
    if not isinstance(test_set, TestSet):
        raise UsageError(f"test_set: expected a TestSet, got {type(test_set).__name__}")
    if isinstance(n_rollouts, bool) or not isinstance(n_rollouts, (int, np.integer)) or n_rollouts < 1:
        raise UsageError(f"n_rollouts: must be a positive integer, got {n_rollouts!r}")
    test_task = test_set.task(task)
    policies = _policies_per_distribution(policy, test_set.n_dists)
    env = system_of(test_task).make_env()
    # one seed per distribution (not one for the batch) so that a per-distribution policy and
    # one shared policy meet the same initial states and noise (common random numbers)
    seeds = [int(s.generate_state(1)[0]) for s in np.random.SeedSequence(seed).spawn(test_set.n_dists)]
    batches = [sample_rollouts(env, p, [j], int(n_rollouts), seed=s) for j, (p, s) in enumerate(zip(policies, seeds))]
    traj = Trajectories.concatenate(batches)
    return Evaluation.from_trajectories(traj, system_of(test_task).success_test(), test_set=test_set, seed=seed)


def reference_evaluations(task: Task, test_set: TestSet, n_rollouts: int = TEST_ROLLOUTS, seed: int | None = 0,
                          action_variance: float = 1e-4) -> dict[str, Evaluation]:
    """Return ``{"oracle": …, "lqr": …}``: the exact-model yardsticks evaluated on the test set (SPEC §10).

    For every test distribution the exact-model optimum and the noise-blind LQR are solved for
    that start (:func:`~emgps_casadi.evaluation.yardsticks.exact_model_optimum`, about 1 s per
    distribution after a one-off graph build; cached) and run exactly like a policy, with the
    same seed, so a learned policy evaluated with that seed meets the same noise.
    ``action_variance`` is the executed exploration ``Σ_k`` of both (the default of the references).
    """
    test_task = test_set.task(task)
    system = system_of(test_task)
    ctls = [system.yardstick_controllers(j, action_variance) for j in range(test_set.n_dists)]
    return {key: evaluate_policy(task, [c[key] for c in ctls], test_set, n_rollouts, seed) for key in ("oracle", "lqr")}
