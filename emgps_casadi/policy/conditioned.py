"""A global policy that sees its condition's target beside the measured state (SPEC §12).

GPS's arm policies see the target through the end-effector points, so one network serves
targets it was not trained on. Here the policy's input is ``[x̃; t_c]``: the training pairs get
each sample's condition input appended (:func:`with_condition_inputs`), and rolling the policy
out from condition ``c`` appends ``t_c`` to every measurement (:class:`ConditionedPolicy`). A
task without per-condition inputs (the point mass) keeps the measured state alone.
"""

from __future__ import annotations

from typing import Mapping

import numpy as np

from ..errors import UsageError, finite_array
from ..rollouts import batch_actions
from .targets import PolicyTargets


def _input(value) -> np.ndarray | None:
    if value is None:
        return None
    return finite_array("condition input", value).reshape(-1)


def with_condition_inputs(pairs: PolicyTargets, inputs: Mapping[int, object]) -> PolicyTargets:
    """Return ``pairs`` with each sample's condition input ``inputs[c]`` appended to its state.

    ``inputs`` maps every condition in ``pairs.condition_index`` to a vector, or all of them to
    ``None`` (the pairs are returned unchanged).
    """
    conds = np.unique(pairs.condition_index)
    vals = {int(c): _input(inputs[int(c)]) if int(c) in inputs else "missing" for c in conds}
    missing = [c for c, v in vals.items() if isinstance(v, str)]
    if missing:
        raise UsageError(f"condition inputs: none given for condition(s) {missing}")
    if all(v is None for v in vals.values()):
        return pairs
    if any(v is None for v in vals.values()) or len({v.size for v in vals.values()}) != 1:
        raise UsageError("condition inputs: every condition needs an input of one size, or none does")
    extra = np.stack([vals[int(c)] for c in pairs.condition_index])
    return pairs._replace(states=np.concatenate([pairs.states, extra], axis=1))


class ConditionedPolicy:
    """``policy`` acting on ``[x̃; extra]``: what the rollouts of one condition call (``policy(k, obs, rng)``)."""

    def __init__(self, policy, extra):
        self.policy, self.extra = policy, _input(extra)

    def _inputs(self, obs) -> np.ndarray:
        x = np.asarray(obs, dtype=float)
        return np.concatenate([x, np.broadcast_to(self.extra, x.shape[:-1] + self.extra.shape)], axis=-1)

    def mean(self, obs, k=None) -> np.ndarray:
        """The policy's mean action at measurements ``obs [..., nx]``."""
        return self.policy.mean(self._inputs(obs), k)

    @property
    def cov(self) -> np.ndarray:
        return self.policy.cov

    def __call__(self, k: int, obs, rng: np.random.Generator) -> np.ndarray:
        return self.policy(k, self._inputs(obs), rng)

    def act_batch(self, k: int, obs, rngs) -> np.ndarray:
        """The policy's actions for each row of ``obs [n, nx]`` (see :func:`~emgps_casadi.rollouts.batch_actions`)."""
        return batch_actions(self.policy, k, self._inputs(obs), rngs)


def for_condition(policy, extra):
    """Return ``policy`` as condition ``c``'s rollouts call it: wrapped with ``extra`` (its target), or as it is."""
    return policy if extra is None else ConditionedPolicy(policy, extra)
