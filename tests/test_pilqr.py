"""PILQR (SPEC §8): it keeps an optimal LQR controller, its residual step corrects a biased model, and the
replay behind the residual starts from the model's mean initial state (GPS's ``approximated_cost``)."""

import numpy as np
import pytest

from emgps_casadi.controllers import LinearGaussianController
from emgps_casadi.costs import QuadraticCost
from emgps_casadi.trajopt import finite_horizon_lqr
from emgps_casadi.trajopt.kl_lqr import kl_lqr_per_step
from emgps_casadi.trajopt.pilqr import pilqr_update, replayed_costs

K, NX, NU = 10, 2, 1
A = np.broadcast_to(np.array([[1.0, 0.1], [0.0, 1.0]]), (K, NX, NX))
B = np.broadcast_to(np.array([[0.0], [0.1]]), (K, NX, NU))
COST = QuadraticCost(np.diag([1.0, 0.1]), 0.01 * np.eye(NU), np.array([1.0, 0.0]), np.zeros(NU))
M1, P1 = np.zeros(NX), 1e-6 * np.eye(NX)


def simulate(c, ctl, n, seed):
    rng = np.random.default_rng(seed)
    X = np.zeros((n, K + 1, NX))
    U = np.empty((n, K, NU))
    for k in range(K):
        U[:, k] = X[:, k] @ ctl.F[k].T + ctl.e[k] + rng.standard_normal((n, NU)) @ ctl.chol[k]
        X[:, k + 1] = X[:, k] @ A[k].T + U[:, k] @ B[k].T + c[k]
    return X, U, COST.value(X[:, :-1], U)


def true_cost(c, ctl, n=20_000):
    return simulate(c, ctl, n, 99)[2].sum(1).mean()


def test_pilqr_keeps_an_optimal_lqr_controller():
    c = np.zeros((K, NX))
    lqr = finite_horizon_lqr(A, B, c, COST, K, variance=0.05)
    X, U, Y = simulate(c, lqr, 300, 1)
    # the exact model explains every rollout: no residual
    np.testing.assert_allclose(replayed_costs(A, B, c, lqr, X, U, COST, M1), Y, atol=1e-10)
    res = pilqr_update(A, B, c, np.zeros((K, NX, NX)), COST, lqr, X, U, Y, 0.1, M1, P1)
    np.testing.assert_allclose(res.residual, 0.0, atol=1e-10)
    base = true_cost(c, lqr)
    assert true_cost(c, res.controller) <= base * 1.01  # not worse than the optimum it started from


def test_the_residual_step_corrects_a_biased_model():
    c_true = np.zeros((K, NX))
    c_model = c_true.copy()
    c_model[:, 1] = 0.5  # the fitted model believes in a drift the system does not have
    W = np.zeros((K, NX, NX))
    prev = LinearGaussianController.constant(K, NX, NU, variance=0.5)
    X, U, Y = simulate(c_true, prev, 1000, 2)
    eps = 0.5
    plain = kl_lqr_per_step(A, B, c_model, W, COST, M1, P1, prev, eps).controller
    res = pilqr_update(A, B, c_model, W, COST, prev, X, U, Y, eps, M1, P1)
    assert np.std(res.residual.sum(1)) > 0.1  # the model misses something, and PI² sees it
    unbiased = kl_lqr_per_step(A, B, c_true, W, COST, M1, P1, prev, eps).controller
    j_plain, j_pilqr, j_exact = (true_cost(c_true, ctl) for ctl in (plain, res.controller, unbiased))
    assert j_plain > j_exact + 1.0  # the bias costs the LQR step (measured 10.9 against 8.7) …
    assert j_pilqr < j_plain - 0.33 * (j_plain - j_exact)  # … and the residual recovers part of it (measured 57 %)
    np.testing.assert_array_equal(res.controller.F, plain.F)  # the gains are the LQR step's
    # a residual the caller already computed (GPS:iLQG's step rule needs it first) gives the same step
    given = pilqr_update(A, B, c_model, W, COST, prev, X, U, Y, eps, M1, P1,
                         residual=Y - replayed_costs(A, B, c_model, prev, X, U, COST, M1))
    np.testing.assert_array_equal(given.controller.e, res.controller.e)
    with pytest.raises(ValueError, match="residual: must have shape"):
        pilqr_update(A, B, c_model, W, COST, prev, X, U, Y, eps, M1, P1, residual=Y[:, :-1])


def test_pilqr_rejects_bad_input():
    c = np.zeros((K, NX))
    ctl = LinearGaussianController.constant(K, NX, NU)
    X, U, Y = simulate(c, ctl, 5, 3)
    U[0, 0, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        pilqr_update(A, B, c, np.zeros((K, NX, NX)), COST, ctl, X, U, Y, 0.1, M1, P1)


def replay_by_hand(m1, A_, B_, c_, ctl, noise, cost):
    """Each rollout's exploration noise pushed through ``ctl`` and the mean dynamics from ``m1``, one rollout at a time."""
    N, K_ = noise.shape[:2]
    out = np.empty((N, K_))
    for i in range(N):
        x = np.array(m1, float)
        for k in range(K_):
            u = ctl.F[k] @ x + ctl.e[k] + ctl.chol[k].T @ noise[i, k]
            dx, du = x - cost.x_target, u - cost.u_target
            out[i, k] = dx @ cost.Qx @ dx + du @ cost.Qu @ du
            x = A_[k] @ x + B_[k] @ u + c_[k]
    return out


def test_the_replay_starts_from_the_models_mean_initial_state():
    # GPS's approximated_cost starts every replay at x0mu; a rollout's own first state would
    # hide the initial-state spread from the residual (SPEC §8)
    rng = np.random.default_rng(5)
    n = 40
    ctl = LinearGaussianController(rng.standard_normal((K, NU, NX)) * 0.5, rng.standard_normal((K, NU)),
                                   np.broadcast_to(0.7 * np.eye(NU), (K, NU, NU)).copy())
    m1 = np.array([0.2, -0.1])
    c_true, c_model = np.zeros((K, NX)), np.full((K, NX), 0.05)
    X = np.empty((n, K + 1, NX))
    U, noise = np.empty((n, K, NU)), rng.standard_normal((n, K, NU))
    X[:, 0] = m1 + rng.standard_normal((n, NX)) * 0.3
    for k in range(K):
        U[:, k] = X[:, k] @ ctl.F[k].T + ctl.e[k] + noise[:, k] @ ctl.chol[k]
        X[:, k + 1] = X[:, k] @ A[k].T + U[:, k] @ B[k].T + c_true[k]
    Y = COST.value(X[:, :-1], U)
    expected = replay_by_hand(m1, A, B, c_model, ctl, noise, COST)
    np.testing.assert_allclose(replayed_costs(A, B, c_model, ctl, X, U, COST, m1), expected, rtol=1e-10, atol=1e-10)
    res = pilqr_update(A, B, c_model, np.zeros((K, NX, NX)), COST, ctl, X, U, Y, 0.2, m1, 0.09 * np.eye(NX))
    np.testing.assert_allclose(res.residual, Y - expected, rtol=1e-10, atol=1e-10)
    # one start per rollout is still possible, and is a different replay
    own = replayed_costs(A, B, c_model, ctl, X, U, COST, X[:, 0])
    by_hand = np.concatenate([replay_by_hand(X[i, 0], A, B, c_model, ctl, noise[i:i + 1], COST) for i in range(n)])
    np.testing.assert_allclose(own, by_hand, rtol=1e-10, atol=1e-10)
    assert np.abs(own - expected).max() > 1e-3
    with pytest.raises(ValueError, match="m1: must be"):
        replayed_costs(A, B, c_model, ctl, X, U, COST, np.zeros(3))


def test_gps_ilqg_replays_from_the_fitted_models_mean_initial_state():
    from emgps_casadi.config import Task
    from emgps_casadi.dynamics.exact import exact_model
    from emgps_casadi.envs import PointMass
    from emgps_casadi.gps import GPSSettings, initial_controller, pilqr_gps
    from emgps_casadi.rollouts import sample_rollouts

    task = Task(horizon=8).replace(noise__variance=0.3)
    settings = GPSSettings(algorithm="gps-ilqg")
    ctl = initial_controller(task, settings)
    samples = sample_rollouts(PointMass(task), ctl, [0], 6, seed=1)
    model = exact_model(task, 0)
    assert np.abs(samples.observations[:, 0] - model.x1_mean).max() > 0.1  # the starts do differ from the mean
    state = pilqr_gps.initial_state(ctl, task.horizon)
    _, info = pilqr_gps.c_step(state, samples, settings, model=model, linearization=ctl, cost=task.make_cost(),
                               iteration=1)
    noise = np.stack([np.linalg.solve(ctl.chol[k].T, (samples.actions[:, k] - samples.observations[:, k] @ ctl.F[k].T
                                                       - ctl.e[k]).T).T for k in range(task.horizon)], axis=1)
    R = samples.costs - replay_by_hand(model.x1_mean, model.Ad, model.Bd, model.cd, ctl, noise, task.make_cost())
    assert info["residual_share"] == pytest.approx(np.abs(R).sum() / np.abs(samples.costs).sum(), rel=1e-9)
