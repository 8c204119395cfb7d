"""GPS building blocks: the policy linearisation of MD-GPS (SPEC §8, GPS's constant policy prior)."""

import numpy as np
import pytest

from emgps_casadi.gps import linearize_policy


def per_step(fn_of_step, K, N):
    """Return ``mean_fn`` for rows ordered (n, k), k fastest, from a per-step ``fn_of_step(k, x)``."""
    k_of_row = np.tile(np.arange(K), N)

    def mean_fn(x):
        return np.stack([fn_of_step(k, xi) for k, xi in zip(k_of_row, x)])

    return mean_fn


def map_fit_as_ridge(X, mu, strength, first):
    """The normal-inverse-Wishart MAP fit of ``[x; μ]``, written as ridge regression on centred data.

    An independent route to the same estimate: with ``m = 0`` and ``Φ = strength·blockdiag(I,
    1e-5·I)``, the conditional of ``N(mean, (N·Ŝ + Φ)/(N + n0))`` is least squares on the centred
    pairs with ``√strength·I`` rows (and ``√((N+n0)·1e-8)·I`` at the first step) appended below.
    """
    N, nx = X.shape
    nu = mu.shape[1]
    n0 = strength
    Xc, Uc = X - X.mean(0), mu - mu.mean(0)
    extra = [np.sqrt(strength) * np.eye(nx)] + ([np.sqrt((N + n0) * 1e-8) * np.eye(nx)] if first else [])
    Z = np.vstack([Xc] + extra)
    T = np.vstack([Uc] + [np.zeros((nx, nu))] * len(extra))
    G, *_ = np.linalg.lstsq(Z, T, rcond=None)
    R = T - Z @ G
    F = G.T
    return F, mu.mean(0) - F @ X.mean(0), (R.T @ R + 1e-5 * strength * np.eye(nu)) / (N + n0)


def test_the_fit_is_the_map_estimate_of_gps_policy_prior():
    rng = np.random.default_rng(3)
    N, K, nx, nu = 8, 3, 3, 2
    X = rng.standard_normal((N, K, nx)) * [1.0, 3.0, 0.2] + [0.0, 20.0, -4.0]
    W = rng.standard_normal((nu, nx))
    mean_fn = lambda x: np.tanh(x @ W.T / 5.0) * 3.0 + x[:, :1] ** 2 * 0.1  # noqa: E731 - not linear
    policy_cov = np.stack([np.diag([0.1, 0.2]) * (k + 1) for k in range(K)])
    mu = mean_fn(X.reshape(N * K, nx)).reshape(N, K, nu)
    for strength in (1e-4, 0.5):  # the GPS default, and one strong enough to matter at N = 8
        lin = linearize_policy(mean_fn, X, policy_cov, prior_strength=strength)
        for k in range(K):
            F, e, cov = map_fit_as_ridge(X[:, k], mu[:, k], strength, first=k == 0)
            np.testing.assert_allclose(lin.F[k], F, rtol=1e-9, atol=1e-12)
            np.testing.assert_allclose(lin.e[k], e, rtol=1e-9, atol=1e-10)
            np.testing.assert_allclose(lin.cov[k], cov + policy_cov[k], rtol=1e-8, atol=1e-12)


def test_a_linear_policy_on_states_with_a_large_mean_is_recovered():
    # the point mass's y runs from about 5 to 40: the offset must not be shrunk towards zero
    rng = np.random.default_rng(0)
    N, K, nx, nu = 20, 6, 4, 2
    centre = np.array([[2.0, 5.0 + 7.0 * k, 1.0, 14.0] for k in range(K)])
    X = centre + rng.standard_normal((N, K, nx))
    F = rng.standard_normal((K, nu, nx))
    e = 10.0 * rng.standard_normal((K, nu))
    lin = linearize_policy(per_step(lambda k, x: F[k] @ x + e[k], K, N), X, 0.1 * np.eye(nu))
    np.testing.assert_allclose(lin.F, F, atol=1e-3)
    np.testing.assert_allclose(lin.e, e, atol=1e-3)
    np.testing.assert_allclose(lin.cov, np.broadcast_to(0.1 * np.eye(nu), (K, nu, nu)), atol=1e-4)


def test_a_deterministic_first_state_gets_no_gains_there():
    # every rollout starts from the same x₀: the data say nothing about the gains at step 0
    rng = np.random.default_rng(1)
    N, K, nx, nu = 20, 3, 4, 2
    X = rng.standard_normal((N, K, nx)) + [0.0, 5.0, 0.0, 0.0]
    X[:, 0] = [0.3, 5.0, -0.2, 0.0]
    mean_fn = lambda x: np.tanh(x[:, :2] / 10.0) * 50.0 + 0.5 * x[:, 2:]  # noqa: E731
    lin = linearize_policy(mean_fn, X, np.eye(nu))
    np.testing.assert_allclose(lin.F[0], 0.0, atol=1e-10)
    np.testing.assert_allclose(lin.e[0], mean_fn(X[:1, 0])[0], rtol=1e-12)
    np.testing.assert_allclose(lin.cov[0], np.eye(nu), atol=1e-8)
    assert np.abs(lin.F[1:]).max() > 0.1  # the later steps do vary, and get their gains


def test_without_the_prior_a_linear_policy_is_recovered_exactly():
    rng = np.random.default_rng(0)
    K, nx, nu = 5, 4, 2
    F = rng.standard_normal((K, nu, nx))
    e = rng.standard_normal((K, nu))
    X = rng.standard_normal((50, K, nx))
    lin = linearize_policy(per_step(lambda k, x: F[k] @ x + e[k], K, 50), X, 0.1 * np.eye(nu), prior_strength=0.0)
    # exact from step 1 on; step 0 keeps GPS's 1e-8 regularisation of the states' covariance
    np.testing.assert_allclose(lin.F[1:], F[1:], atol=1e-10)
    np.testing.assert_allclose(lin.e[1:], e[1:], atol=1e-10)
    np.testing.assert_allclose(lin.F[0], F[0], atol=1e-6)
    np.testing.assert_allclose(lin.cov, np.broadcast_to(0.1 * np.eye(nu), (K, nu, nu)), atol=1e-7)


def test_a_nonlinear_policy_gets_its_least_squares_fit_and_residual_covariance():
    rng = np.random.default_rng(1)
    X = rng.standard_normal((400, 2, 1))
    lin = linearize_policy(lambda x: np.tanh(x), X, np.eye(1) * 1e-3, prior_strength=0.0)
    Z = np.hstack([X[:, 1], np.ones((400, 1))])
    G, *_ = np.linalg.lstsq(Z, np.tanh(X[:, 1]), rcond=None)  # an independent least-squares fit
    assert lin.F[1, 0, 0] == pytest.approx(G[0, 0], rel=1e-10)
    assert lin.e[1, 0] == pytest.approx(G[1, 0], rel=1e-8, abs=1e-12)
    resid = np.tanh(X[:, 1]) - Z @ G
    assert lin.cov[1, 0, 0] == pytest.approx(np.mean(resid**2) + 1e-3, rel=1e-8)


def test_identical_states_are_well_posed_with_the_prior():
    X = np.ones((10, 3, 2))  # no spread at all: the prior keeps the fit finite
    lin = linearize_policy(lambda x: x[:, :1] * 2.0, X, np.eye(1))
    np.testing.assert_allclose(lin.F, 0.0, atol=1e-12)
    np.testing.assert_allclose(lin.e[:, 0], 2.0, rtol=1e-12)  # the mean action, unshrunk
    with pytest.raises(ValueError, match="NaN"):
        linearize_policy(lambda x: x, np.full((3, 2, 1), np.nan), np.eye(1))
    with pytest.raises(ValueError, match="prior_strength: must be a non-negative number"):
        linearize_policy(lambda x: x, X, np.eye(2), prior_strength=-1.0)
    with pytest.raises(ValueError, match="step 1: the states' covariance is singular"):
        linearize_policy(lambda x: x, X, np.eye(2), prior_strength=0.0)
