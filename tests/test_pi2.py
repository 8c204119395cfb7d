"""PI² (SPEC §8): the KL dual's temperature, and an update that moves towards the LQR on an LQ problem."""

import numpy as np
import pytest

from emgps_casadi.controllers import LinearGaussianController
from emgps_casadi.costs import QuadraticCost
from emgps_casadi.trajopt import finite_horizon_lqr
from emgps_casadi.trajopt.pi2 import pi2_update, temperature


def test_temperature_meets_the_kl_of_its_weights():
    """At the dual's minimiser the weights' KL from uniform equals ε (when η is above its floor)."""
    rng = np.random.default_rng(0)
    S = rng.gamma(2.0, 3.0, size=200)
    for eps in (0.2, 1.0, 2.0):
        eta = temperature(S, eps)
        w = np.exp(-(S - S.min()) / eta)
        w /= w.sum()
        kl = np.sum(w * np.log(w * len(S)))
        assert kl == pytest.approx(eps, rel=1e-3)
    assert temperature(np.full(10, 3.0), 1.0) >= 1e-3  # equal costs: any η, kept above the floor


def simulate(A, B, c, ctl, x0, n, rng, cost):
    K, nx = ctl.K, A.shape[1]
    X = np.empty((n, K + 1, nx))
    U = np.empty((n, K, ctl.nu))
    X[:, 0] = x0
    for k in range(K):
        U[:, k] = X[:, k] @ ctl.F[k].T + ctl.e[k] + rng.standard_normal((n, ctl.nu)) @ ctl.chol[k]
        X[:, k + 1] = X[:, k] @ A.T + U[:, k] @ B.T + c
    return X, U, cost.value(X[:, :-1], U)


def test_pi2_moves_towards_the_lqr_on_a_linear_quadratic_problem():
    rng = np.random.default_rng(1)
    K, nx, nu = 10, 2, 1
    A = np.array([[1.0, 0.1], [0.0, 1.0]])
    B = np.array([[0.0], [0.1]])
    c = np.zeros(nx)
    cost = QuadraticCost(np.diag([1.0, 0.1]), 0.01 * np.eye(nu), np.array([1.0, 0.0]), np.zeros(nu))
    lqr = finite_horizon_lqr(A, B, c, cost, K, variance=1e-6)
    # the LQR's gains (PI² keeps F), a wrong feed-forward and real exploration
    ctl = LinearGaussianController.from_covariance(lqr.F, lqr.e + 2.0, np.broadcast_to(np.eye(nu), (K, nu, nu)))
    x0 = np.zeros(nx)
    err0 = np.abs(ctl.e - lqr.e).max()
    costs = []
    for _ in range(15):
        X, U, Y = simulate(A, B, c, ctl, x0, 200, rng, cost)
        costs.append(Y.sum(1).mean())
        ctl = pi2_update(ctl, X, U, Y, epsilon=1.0).controller
    assert np.abs(ctl.e - lqr.e).max() < 0.3 * err0
    # most of the excess cost over the LQR (at the same exploration) is gone
    ref = lqr.with_params(chol=ctl.chol)
    ref_cost = simulate(A, B, c, ref, x0, 4000, np.random.default_rng(2), cost)[2].sum(1).mean()
    assert costs[0] - ref_cost > 0.5  # the start is clearly worse …
    assert np.mean(costs[-3:]) - ref_cost < 0.2 * (costs[0] - ref_cost)  # … and PI² removes most of it
    np.testing.assert_array_equal(ctl.F, lqr.F)
    # covariance damping keeps Σ a scaled copy of the old one and positive definite
    assert np.all(np.linalg.eigvalsh(ctl.cov) > 0)


def test_pi2_rejects_bad_input():
    ctl = LinearGaussianController.constant(3, 2, 1)
    with pytest.raises(ValueError, match="NaN"):
        pi2_update(ctl, np.zeros((4, 4, 2)), np.full((4, 3, 1), np.nan), np.zeros((4, 3)))
    with pytest.raises(ValueError, match="disagree"):
        pi2_update(ctl, np.zeros((4, 4, 2)), np.zeros((5, 3, 1)), np.zeros((4, 3)))
