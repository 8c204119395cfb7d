"""A global policy that sees what its task gives it from each condition (SPEC §12): the pairs and the rollouts agree on its input."""

import numpy as np
import pytest

from emgps_casadi import UsageError
from emgps_casadi.policy import AppendTarget, ConditionedPolicy, PolicyTargets, for_condition, with_condition_inputs


def pairs(conditions):
    n = len(conditions)
    return PolicyTargets(np.arange(3 * n, dtype=float).reshape(n, 3), np.zeros((n, 1)), np.ones((n, 1, 1)),
                         np.zeros(n, int), np.asarray(conditions))


def test_each_sample_gets_its_own_conditions_input():
    p = with_condition_inputs(pairs([0, 1, 0]), {0: [10.0, 20.0], 1: [30.0, 40.0]})
    np.testing.assert_array_equal(p.states[:, 3:], [[10, 20], [30, 40], [10, 20]])
    np.testing.assert_array_equal(p.states[:, :3], pairs([0, 1, 0]).states)
    same = with_condition_inputs(pairs([0, 1]), {0: None, 1: None})  # the point mass: as it is
    np.testing.assert_array_equal(same.states, pairs([0, 1]).states)


def test_a_function_of_the_measurements_replaces_each_samples_state():
    """A task's own input (Reacher's fingertip features): each condition's function on its own rows only."""
    shift = {0: lambda x: np.concatenate([x, x[:, :1] - 100.0], axis=1),
             1: lambda x: np.concatenate([x, x[:, :1] + 100.0], axis=1)}
    p = with_condition_inputs(pairs([1, 0, 1]), shift)
    x = pairs([1, 0, 1]).states
    np.testing.assert_array_equal(p.states, np.column_stack([x, x[:, 0] + [100, -100, 100]]))
    # the same function in the rollouts: ConditionedPolicy feeds it every measurement
    inner = Recorder()
    ConditionedPolicy(inner, shift[0])(0, np.array([[1.0, 2.0, 3.0]]), np.random.default_rng(0))
    np.testing.assert_array_equal(inner.seen[-1], [[1, 2, 3, -99]])


@pytest.mark.parametrize("inputs, match", [
    ({0: [1.0, 2.0]}, r"none given for condition\(s\) \[1\]"),
    ({0: [1.0, 2.0], 1: None}, "every condition needs an input of one size"),
    ({0: [1.0, 2.0], 1: [1.0]}, "every condition needs an input of one size"),
    ({0: [np.nan, 2.0], 1: [1.0, 2.0]}, "must be finite"),
    ({0: AppendTarget([1.0]), 1: lambda x: x}, "every condition needs an input of one size"),
    ({0: lambda x: x * np.nan, 1: lambda x: x}, r"condition 0's policy input"),
])
def test_inconsistent_inputs_are_refused(inputs, match):
    with pytest.raises(UsageError, match=match):
        with_condition_inputs(pairs([0, 1]), inputs)


class Recorder:
    """A stand-in policy that returns the first input component and remembers what it saw."""

    cov = np.ones((2, 1, 1))

    def __init__(self):
        self.seen = []

    def __call__(self, k, obs, rng):
        self.seen.append(np.asarray(obs))
        return obs[..., :1]

    def mean(self, obs, k=None):
        self.seen.append(np.asarray(obs))
        return obs[..., :1]


def test_a_conditioned_policy_appends_the_target_to_every_measurement():
    inner = Recorder()
    policy = ConditionedPolicy(inner, [7.0, 8.0])
    policy(0, np.array([1.0, 2.0, 3.0]), np.random.default_rng(0))
    np.testing.assert_array_equal(inner.seen[-1], [1, 2, 3, 7, 8])
    policy.mean(np.zeros((4, 3)), np.arange(4))
    assert inner.seen[-1].shape == (4, 5) and np.all(inner.seen[-1][:, 3:] == [7, 8])
    assert policy.cov is inner.cov
    assert for_condition(inner, None) is inner
    with pytest.raises(UsageError, match="needs a policy input"):
        ConditionedPolicy(inner, None)
