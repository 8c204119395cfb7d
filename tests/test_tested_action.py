"""EM's optional penalty on the tested action (SPEC §10 [departure]): the tested action each success
test names agrees with the test itself, the penalised cost's expansion is exact, and on the exact
point mass the penalty buys the success the test asks for at almost no true cost."""

import numpy as np
import pytest

from emgps_casadi.config import Task
from emgps_casadi.costs import TestedActionPenalty, with_tested_action_penalty
from emgps_casadi.dynamics.exact import exact_model
from emgps_casadi.em import EMSettings, EMTrajectoryOptimizer
from emgps_casadi.envs.reacher import ReacherSuccessTest
from emgps_casadi.errors import UsageError
from emgps_casadi.evaluation import SuccessTest, exact_model_optimum, expected_cost
from emgps_casadi.rollouts import Trajectories
from emgps_casadi.tasks import system_of


def _batch(actions: np.ndarray, K: int, states: np.ndarray) -> Trajectories:
    N = actions.shape[0]
    A = np.zeros((N, K, 2))
    A[:, K - 2] = actions
    X = np.broadcast_to(states, (N, K + 1, 4)).copy()
    return Trajectories(states=X, observations=X, actions=A, costs=np.zeros((N, K)), observed_costs=np.ones((N, K)),
                        condition=np.zeros(N, int))


@pytest.mark.parametrize("radii", [(0.4, 1.5), (1.0, 0.2)])
def test_the_point_mass_tested_action_is_the_ellipse_the_test_applies(radii):
    K, rng = 6, np.random.default_rng(0)
    test = SuccessTest(action_radii=radii, action_center=(0.3, -0.2))
    tested = test.tested_action(K)
    u = tested.center + 1.2 * np.asarray(radii) * rng.normal(size=(400, 2))
    # the tested state at the target, so only the action decides
    X = np.zeros(4)
    X[:2] = test.position_center
    inside = np.einsum("ni,ij,nj->n", u - tested.center, tested.metric, u - tested.center) <= 1.0
    assert tested.step == K - 2
    np.testing.assert_array_equal(test.passes(_batch(u, K, X)), inside)
    assert 50 < inside.sum() < 350


def test_the_reacher_tested_action_is_the_ball_its_test_applies():
    K, rng = 5, np.random.default_rng(1)
    target = np.array([0.1, 0.1])
    test = ReacherSuccessTest([target], radius=10.0)  # any fingertip position passes: only the action decides
    tested = test.tested_action(K)
    u = rng.normal(scale=0.3, size=(400, 2))
    inside = np.einsum("ni,ij,nj->n", u, tested.metric, u) <= 1.0
    assert tested.step == K - 2
    np.testing.assert_array_equal(test.passes(_batch(u, K, np.zeros(4))), inside)
    assert 50 < inside.sum() < 350


def test_the_penalised_expansion_is_the_cost_plus_the_penalty_at_every_point():
    task = Task()
    cost, tested = task.make_cost(), system_of(task).tested_action()
    w, K, rng = 7.5, task.horizon, np.random.default_rng(2)
    pen = TestedActionPenalty(cost, tested, w)
    X, U = rng.normal(size=(K + 1, 4)), rng.normal(size=(K, 2))
    running, final = pen.expand(X, U)
    assert final is None
    x, u = rng.normal(size=(50, 4)), rng.normal(size=(50, 2))
    for k in (0, tested.step, K - 1):
        du = u - tested.center
        extra = w * np.einsum("ni,ij,nj->n", du, tested.metric, du) if k == tested.step else 0.0
        np.testing.assert_allclose(running.step_value(k, x, u), cost.value(x, u) + extra, rtol=1e-12)
    states, actions = rng.normal(size=(3, K + 1, 4)), rng.normal(size=(3, K, 2))
    direct = cost.stage_costs(states, actions)
    du = actions[:, tested.step] - tested.center
    direct[:, tested.step] += w * np.einsum("ni,ij,nj->n", du, tested.metric, du)
    np.testing.assert_allclose(pen.stage_costs(states, actions), direct, rtol=1e-12)


def test_a_weight_needs_a_tested_action_and_zero_is_the_plain_cost():
    cost = Task().make_cost()
    assert with_tested_action_penalty(cost, None, 0.0) is cost
    with pytest.raises(UsageError, match="^tested_action_weight: the task's success test names no tested action"):
        EMTrajectoryOptimizer(cost, EMSettings(tested_action_weight=1.0))
    with pytest.raises(UsageError, match="^tested_action_weight: must be a non-negative number"):
        EMSettings(tested_action_weight=-1.0)


def test_on_the_exact_model_the_penalty_buys_success_at_almost_no_true_cost():
    """At the optimum the test passes about 70 % (the optimum's tested gain amplifies ϖ); EM asked for
    the test (w = 30) takes the tested gain to zero and the success probability to 1, for a true
    cost within 0.01 % of the optimum's (the ridge of docs/success_ridge.md)."""
    task = Task()
    system = system_of(task)
    tested = system.tested_action()
    optimum = exact_model_optimum(task, 0)
    model = exact_model(task, 0)
    p_opt = system.success_probability(optimum.controller, 0)
    assert 0.6 < p_opt < 0.8
    opt = EMTrajectoryOptimizer(task.make_cost(), EMSettings(tested_action_weight=30.0), tested_action=tested)
    ctl, _ = opt.fit(model, optimum.controller, iterations=2)
    assert system.success_probability(ctl, 0) > 0.99
    assert np.abs(ctl.F[tested.step]).max() < 0.05 * np.abs(optimum.controller.F[tested.step]).max()
    assert expected_cost(task, ctl, 0) < optimum.expected_cost * (1 + 1e-4)
