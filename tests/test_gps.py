"""GPS building blocks: the policy linearisation of MD-GPS (SPEC §8)."""

import numpy as np
import pytest

from emgps_casadi.gps import linearize_policy


def test_a_linear_policy_is_recovered_exactly():
    rng = np.random.default_rng(0)
    K, nx, nu = 5, 4, 2
    F = rng.standard_normal((K, nu, nx))
    e = rng.standard_normal((K, nu))
    X = rng.standard_normal((50, K, nx))
    k_of_row = np.tile(np.arange(K), 50)  # rows are (n, k) in C order: k varies fastest

    def mean_fn(x):
        return np.einsum("rux,rx->ru", F[k_of_row], x) + e[k_of_row]

    lin = linearize_policy(mean_fn, X, 0.1 * np.eye(nu), ridge=0.0)
    np.testing.assert_allclose(lin.F, F, atol=1e-10)
    np.testing.assert_allclose(lin.e, e, atol=1e-10)
    np.testing.assert_allclose(lin.cov, np.broadcast_to(0.1 * np.eye(nu), (K, nu, nu)), atol=1e-10)


def test_a_nonlinear_policy_gets_its_least_squares_fit_and_residual_covariance():
    rng = np.random.default_rng(1)
    X = rng.standard_normal((400, 1, 1))
    lin = linearize_policy(lambda x: np.tanh(x), X, np.eye(1) * 1e-3, ridge=0.0)
    Z = np.hstack([X[:, 0], np.ones((400, 1))])
    G, *_ = np.linalg.lstsq(Z, np.tanh(X[:, 0]), rcond=None)  # an independent least-squares fit
    assert lin.F[0, 0, 0] == pytest.approx(G[0, 0], rel=1e-10)
    resid = np.tanh(X[:, 0]) - Z @ G
    assert lin.cov[0, 0, 0] == pytest.approx(np.mean(resid**2) + 1e-3, rel=1e-8)


def test_identical_states_are_well_posed_with_the_prior():
    X = np.ones((10, 3, 2))  # no spread at all: the ridge prior keeps the fit finite
    lin = linearize_policy(lambda x: x[:, :1] * 2.0, X, np.eye(1))
    assert np.all(np.isfinite(lin.F)) and np.all(np.isfinite(lin.e))
    np.testing.assert_allclose(lin.F[:, 0] @ np.ones(2) + lin.e[:, 0], 2.0, rtol=1e-4)  # predicts the data
    with pytest.raises(ValueError, match="NaN"):
        linearize_policy(lambda x: x, np.full((3, 2, 1), np.nan), np.eye(1))
