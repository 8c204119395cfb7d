"""PILQR (SPEC §8): it keeps an optimal LQR controller, and its residual step corrects a biased model."""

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
    return X, U, COST.Y(X[:, :-1], U)


def true_cost(c, ctl, n=20_000):
    return simulate(c, ctl, n, 99)[2].sum(1).mean()


def test_pilqr_keeps_an_optimal_lqr_controller():
    c = np.zeros((K, NX))
    lqr = finite_horizon_lqr(A, B, c, COST, K, variance=0.05)
    X, U, Y = simulate(c, lqr, 300, 1)
    # the exact model explains every rollout: no residual
    np.testing.assert_allclose(replayed_costs(A, B, c, lqr, X, U, COST), Y, atol=1e-10)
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
                         residual=Y - replayed_costs(A, B, c_model, prev, X, U, COST))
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
