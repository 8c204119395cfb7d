"""LinearGaussianController: validation, sampling moments, flat parameters."""

import numpy as np
import pytest

from emgps_casadi.controllers import LinearGaussianController, theta_step_layout


def random_controller(rng, K=3, nx=4, nu=2):
    chol = np.triu(rng.normal(size=(K, nu, nu)))
    idx = np.arange(nu)
    chol[:, idx, idx] = np.abs(chol[:, idx, idx]) + 0.5
    return LinearGaussianController(F=rng.normal(size=(K, nu, nx)), e=rng.normal(size=(K, nu)), chol=chol)


def test_shapes_and_covariance():
    rng = np.random.default_rng(0)
    ctl = random_controller(rng)
    assert (ctl.K, ctl.nu, ctl.nx) == (3, 2, 4)
    for k in range(ctl.K):
        np.testing.assert_allclose(ctl.cov[k], ctl.chol[k].T @ ctl.chol[k])


def test_sampled_moments():
    rng = np.random.default_rng(1)
    ctl = random_controller(rng, K=1)
    x = rng.normal(size=4)
    draws = np.array([ctl.act(0, x, rng) for _ in range(20000)])
    np.testing.assert_allclose(draws.mean(0), ctl.F[0] @ x + ctl.e[0], atol=0.05)
    np.testing.assert_allclose(np.cov(draws.T), ctl.cov[0], rtol=0.05, atol=0.02)


def test_theta_round_trip_and_layout():
    rng = np.random.default_rng(2)
    ctl = random_controller(rng)
    theta = ctl.to_theta()
    lay = theta_step_layout(4, 2)
    assert lay.size == 4 * 2 + 2 + 3 and theta.shape == (3 * lay.size,)
    back = LinearGaussianController.from_theta(theta, 3, 4, 2)
    for name in ("F", "e", "chol"):
        np.testing.assert_array_equal(getattr(back, name), getattr(ctl, name))
    # vec F is column-major, vech U row by row over the upper triangle (SPEC §3)
    step0 = theta[: lay.size]
    np.testing.assert_array_equal(step0[lay.F], ctl.F[0].T.reshape(-1))
    np.testing.assert_array_equal(step0[lay.chol], [ctl.chol[0, 0, 0], ctl.chol[0, 0, 1], ctl.chol[0, 1, 1]])
    np.testing.assert_array_equal(step0[lay.diag_positions], np.diag(ctl.chol[0]))


def test_from_covariance():
    rng = np.random.default_rng(3)
    M = rng.normal(size=(2, 2, 2))
    cov = M @ M.transpose(0, 2, 1) + np.eye(2)
    ctl = LinearGaussianController.from_covariance(np.zeros((2, 2, 4)), np.zeros((2, 2)), cov)
    np.testing.assert_allclose(ctl.cov, cov)
    with pytest.raises(ValueError, match="not positive definite"):
        LinearGaussianController.from_covariance(np.zeros((1, 2, 4)), np.zeros((1, 2)), -np.eye(2)[None])


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(F=np.zeros((3, 2, 4)), e=np.zeros((3, 3)), chol=np.tile(np.eye(2), (3, 1, 1))), "e must have shape"),
        (dict(F=np.zeros((3, 2, 4)), e=np.zeros((3, 2)), chol=np.tile(np.eye(3), (3, 1, 1))), "chol must have shape"),
        (dict(F=np.zeros((3, 2, 4)), e=np.zeros((3, 2)), chol=np.tile([[1.0, 0], [1.0, 1.0]], (3, 1, 1))), "upper-triangular"),
        (dict(F=np.zeros((3, 2, 4)), e=np.zeros((3, 2)), chol=np.tile([[1.0, 0], [0, -1.0]], (3, 1, 1))), "positive diagonal"),
        (dict(F=np.full((3, 2, 4), np.nan), e=np.zeros((3, 2)), chol=np.tile(np.eye(2), (3, 1, 1))), "NaN"),
        (dict(F=np.zeros((2, 4)), e=np.zeros((3, 2)), chol=np.tile(np.eye(2), (3, 1, 1))), "3 dimensions"),
    ],
)
def test_validation_errors(kwargs, match):
    with pytest.raises(ValueError, match=match):
        LinearGaussianController(**kwargs)


def test_arrays_are_read_only():
    ctl = LinearGaussianController.constant(2, 4, 2, variance=0.5)
    with pytest.raises(ValueError):
        ctl.F[0, 0, 0] = 1.0
