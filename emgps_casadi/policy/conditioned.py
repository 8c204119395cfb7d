"""A global policy that sees its condition beside the measured state (SPEC §12).

GPS's arm policies see the target through the end-effector points: their input holds the joint
state, the end-effector points relative to the target and the points' velocities, so one network
serves targets it was not trained on. Here the task says what its policy sees from each
condition (:meth:`emgps_casadi.tasks.System.policy_input`): a function of the measurement ``x̃``,
``[x̃; t_c]`` by default for conditions with targets (:class:`~emgps_casadi.tasks.policy_input.AppendTarget`), Reacher's
``[x̃; p(q̃) − t_c; ṗ(x̃)]`` (:class:`emgps_casadi.tasks.reacher.FingertipInput`). The training pairs'
states go through each sample's condition's function (:func:`with_condition_inputs`), and the
policy rolled out from condition ``c`` acts on its function of every measurement
(:class:`ConditionedPolicy`). A task whose conditions have no targets (the point mass) keeps the
measured state alone (``None``).
"""

from __future__ import annotations

from typing import Mapping

import numpy as np

from ..errors import UsageError, finite_array
from ..rollouts import batch_actions
from ..tasks.policy_input import AppendTarget, PolicyInput
from .targets import PolicyTargets


def as_policy_input(value) -> PolicyInput | None:
    """Return ``value`` as a policy input: ``None`` stays ``None``, a callable is used as it is, a vector is appended."""
    if value is None or callable(value):
        return value
    return AppendTarget(value)


def with_condition_inputs(pairs: PolicyTargets, inputs: Mapping[int, object]) -> PolicyTargets:
    """Return ``pairs`` with each sample's state replaced by its condition's policy input.

    ``inputs`` maps every condition in ``pairs.condition_index`` to a policy input (a function of
    the measurements, or a vector to append: :func:`as_policy_input`), or all of them to ``None``
    (the pairs are returned unchanged).
    """
    conds = [int(c) for c in np.unique(pairs.condition_index)]
    missing = [c for c in conds if c not in inputs]
    if missing:
        raise UsageError(f"condition inputs: none given for condition(s) {missing}")
    fns = {c: as_policy_input(inputs[c]) for c in conds}
    if all(f is None for f in fns.values()):
        return pairs
    if any(f is None for f in fns.values()):
        raise UsageError("condition inputs: every condition needs an input of one size, or none does")
    rows = {c: np.flatnonzero(pairs.condition_index == c) for c in conds}
    seen = {c: finite_array(f"condition {c}'s policy input", fns[c](pairs.states[rows[c]]), ndim=2) for c in conds}
    widths = {v.shape[1] for v in seen.values()}
    if len(widths) != 1 or any(v.shape[0] != rows[c].size for c, v in seen.items()):
        raise UsageError("condition inputs: every condition needs an input of one size, or none does")
    states = np.empty((pairs.states.shape[0], widths.pop()))
    for c in conds:
        states[rows[c]] = seen[c]
    return pairs._replace(states=states)


class ConditionedPolicy:
    """``policy`` acting on its condition's input of each measurement: what that condition's rollouts call."""

    def __init__(self, policy, policy_input):
        self.policy, self.policy_input = policy, as_policy_input(policy_input)
        if self.policy_input is None:
            raise UsageError("ConditionedPolicy: needs a policy input (a function of the measurements or a vector)")

    def mean(self, obs, k=None) -> np.ndarray:
        """The policy's mean action at measurements ``obs [..., nx]``."""
        return self.policy.mean(self.policy_input(obs), k)

    @property
    def cov(self) -> np.ndarray:
        return self.policy.cov

    def __call__(self, k: int, obs, rng: np.random.Generator) -> np.ndarray:
        return self.policy(k, self.policy_input(obs), rng)

    def act_batch(self, k: int, obs, rngs) -> np.ndarray:
        """The policy's actions for each row of ``obs [n, nx]`` (see :func:`~emgps_casadi.rollouts.batch_actions`)."""
        return batch_actions(self.policy, k, self.policy_input(obs), rngs)


def for_condition(policy, policy_input):
    """Return ``policy`` as a condition's rollouts call it: seeing ``policy_input`` of each measurement, or as it is (``None``)."""
    return policy if policy_input is None else ConditionedPolicy(policy, policy_input)
