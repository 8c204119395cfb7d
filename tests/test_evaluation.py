"""The success test (hand-computed cases) and the exact-model references (against Monte Carlo)."""

import numpy as np
import pytest

from emgps_casadi.config import Task
from emgps_casadi.em import predicted_cost_to_go
from emgps_casadi.dynamics.exact import exact_model
from emgps_casadi.envs import PointMass
from emgps_casadi.evaluation.success_test import SuccessTest, final_distance, success, summarize
from emgps_casadi.evaluation.yardsticks import (
    exact_model_optimum, expected_cost, initial_state_moments, noise_blind_lqr,
)
from emgps_casadi.rollouts import Trajectories, sample_rollouts


def _trajectories(x_K, u_Km1, K=5, last_state=None, last_action=None):
    """Rollouts whose tested state ``states[:, K-1]`` and action ``actions[:, K-2]`` are given."""
    N = len(x_K)
    states = np.zeros((N, K + 1, 4))
    actions = np.zeros((N, K, 2))
    states[:, K - 1, :2] = x_K
    actions[:, K - 2] = u_Km1
    if last_state is not None:
        states[:, K, :2] = last_state
    if last_action is not None:
        actions[:, K - 1] = last_action
    costs = np.ones((N, K))
    return Trajectories(states=states, observations=states.copy(), actions=actions, costs=costs,
                        observed_costs=np.exp(-costs), condition=np.zeros(N, dtype=int))


def test_success_hand_computed_cases():
    # position ellipse centre [5, 20], radii (0.8, 2.0); action ellipse centre 0, radii (0.4, 1.5)
    x = np.array([[5.0, 20.0],     # centre: in
                  [5.79, 20.0],    # just inside along x
                  [5.81, 20.0],    # just outside along x
                  [5.0, 21.99],    # just inside along y
                  [5.5, 21.5],     # (0.625² + 0.75²) = 0.953: in
                  [5.6, 21.5],     # (0.75² + 0.75²) = 1.125: out
                  [5.0, 20.0]])
    u = np.array([[0.0, 0.0], [0.0, 0.0], [0.0, 0.0], [0.0, 0.0], [0.0, 0.0], [0.0, 0.0],
                  [0.3, 1.0]])     # (0.75² + 0.667²) = 1.007: the action fails
    ok = success(_trajectories(x, u))
    np.testing.assert_array_equal(ok, [True, True, False, True, True, False, False])


def test_success_looks_at_x_K_and_u_K_minus_1_not_the_last_ones():
    # the last state and action are far off but do not count (paper's 1-based x_K, u_{K-1})
    traj = _trajectories([[5.0, 20.0]], [[0.1, 0.1]], last_state=[[50.0, 50.0]], last_action=[[9.0, 9.0]])
    assert success(traj)[0]
    # and a perfect last state and action cannot rescue a bad x_K
    traj = _trajectories([[9.0, 20.0]], [[0.1, 0.1]], last_state=[[5.0, 20.0]], last_action=[[0.0, 0.0]])
    assert not success(traj)[0]
    np.testing.assert_allclose(final_distance(traj), [4.0])


def test_success_test_validation():
    with pytest.raises(ValueError, match="position_radii"):
        SuccessTest(position_radii=(0.8, -1.0))
    with pytest.raises(ValueError, match="horizon"):
        success(_trajectories([[5.0, 20.0]], [[0.0, 0.0]], K=1))


def test_oracle_matches_spec_figures_and_its_monte_carlo_cost(task, oracle):
    # SPEC §10: 256.5 from [0, 5], gains falling from 4.9 to 0.6, last gain 0 (u_K costs only Qu)
    assert oracle.expected_cost == pytest.approx(256.5, abs=0.1)
    gains = -oracle.controller.F[:, 0, 0]
    assert gains[0] == pytest.approx(4.9, abs=0.1) and gains[-2] == pytest.approx(0.62, abs=0.03)
    assert abs(gains[-1]) < 1e-6
    # an independent check of the closed form: Monte Carlo on the pymunk env with measured states
    traj = sample_rollouts(PointMass(task), oracle.controller, [0], 1000, seed=1)
    s = summarize(traj)
    assert abs(s["true_cost"] - oracle.expected_cost) < 3 * s["true_cost_se"]
    assert 0.68 <= s["success_rate"] <= 0.77  # 72 % (SPEC §10); 1000 rollouts: s.e. 1.4 %


def test_noise_blind_lqr_is_worse_and_fails_the_action_ellipse(task, oracle):
    lqr = noise_blind_lqr(task, 0)
    assert lqr.expected_cost == pytest.approx(272.6, abs=0.3)  # SPEC §10: 272.9 over 1000 rollouts
    assert lqr.expected_cost > oracle.expected_cost * 1.05
    traj = sample_rollouts(PointMass(task), lqr.controller, [0], 200, seed=4)
    assert success(traj).mean() < 0.03
    # the oracle is a minimum: the LQR's gains, or any perturbation, cost more
    rng = np.random.default_rng(0)
    worse = oracle.controller.with_params(F=oracle.controller.F + 0.05 * rng.standard_normal(oracle.controller.F.shape))
    assert expected_cost(task, worse, 0) > oracle.expected_cost


def test_expected_cost_agrees_with_the_model_based_prediction(task, oracle):
    # two independent implementations of the moment propagation: CasADi (oracle) and NumPy (EM)
    model = exact_model(task, 0, process_noise=0.0)
    m1, P1 = initial_state_moments(task, 0)
    np.testing.assert_allclose(predicted_cost_to_go(model, oracle.controller, task.make_cost(), m1, P1),
                               oracle.expected_cost, rtol=1e-10)


def test_initial_noise_mode_moves_the_noise_into_x1():
    t = Task()
    t = t.replace(noise__mode="initial")
    m1, P1 = initial_state_moments(t, 0)
    np.testing.assert_allclose(np.diag(P1), [0.4, 0.4, 0.3, 0.3])
    assert np.all(exact_model(t, 0).measurement_variance == 0.0)


def test_oracle_and_lqr_at_a_larger_measurement_noise():
    # SPEC §10 cross-check at ϖ = 0.5: optimum 257.0 / 225.6, noise-blind LQR about 284.5 / 253.2
    t = Task().replace(noise__variance=0.5)
    assert exact_model_optimum(t, 0).expected_cost == pytest.approx(257.0, abs=0.1)
    assert exact_model_optimum(t, 1).expected_cost == pytest.approx(225.6, abs=0.1)
    assert noise_blind_lqr(t, 0).expected_cost == pytest.approx(284.2, abs=0.3)
