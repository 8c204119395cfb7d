"""Property-based tests (hypothesis) on random positive-definite models and controllers.

Each property is checked on many random problems of random sizes, not on one hand-picked case:
the smoother's covariances stay symmetric positive definite and its log-likelihood finite; the
NIW posterior of PD statistics is PD; a controller survives the round trip through ``θ``; the
KL divergence of a controller from itself is zero and grows with the distance; the exact
Hessian of ``L_θ(Y)`` is symmetric and its gradient agrees with a finite difference.
"""

import numpy as np
from hypothesis import given, settings, strategies as st

from emgps_casadi.controllers import LinearGaussianController
from emgps_casadi.dynamics import niw_posterior
from emgps_casadi.inference import closed_loop, filter_hessian, kalman_filter, kalman_smoother
from emgps_casadi.trajopt.kl_lqr import kl_per_step
from random_problems import rand_controller, rand_lgssm, rand_model, rand_pd

seeds = st.integers(0, 2**31 - 1)
FAST = settings(max_examples=30, deadline=None)


def assert_spd(M, rtol=1e-9):
    M = np.asarray(M)
    np.testing.assert_allclose(M, np.swapaxes(M, -1, -2), atol=rtol * max(1.0, np.abs(M).max()))
    assert np.all(np.linalg.eigvalsh(0.5 * (M + np.swapaxes(M, -1, -2))) > 0)


@FAST
@given(seed=seeds, K=st.integers(2, 12), nx=st.integers(1, 4), ny=st.integers(1, 3), N=st.integers(1, 3))
def test_smoother_covariances_stay_spd_and_the_loglik_finite(seed, K, nx, ny, N):
    rng = np.random.default_rng(seed)
    lg = rand_lgssm(rng, K, nx, ny)
    y = rng.standard_normal((N, K, ny)) * 10.0 ** rng.uniform(-2, 2)
    res = kalman_smoother(lg, y, rng.standard_normal(nx), rand_pd(rng, nx, 1.0, 1e-3))
    assert np.all(np.isfinite(res.loglik))
    for covs in (res.covs, res.filtered_covs, res.predicted_covs):
        assert_spd(covs)


@FAST
@given(seed=seeds, D=st.integers(1, 8), n=st.floats(1.0, 1e4), k0=st.floats(1e-3, 1e3), n0=st.floats(1e-3, 1e3))
def test_niw_posterior_of_pd_statistics_is_pd(seed, D, n, k0, n0):
    rng = np.random.default_rng(seed)
    mean, cov = niw_posterior(rng.standard_normal(D), rand_pd(rng, D, 1.0, 1e-6), n, rng.standard_normal(D),
                              rand_pd(rng, D, 1.0, 1e-6), k0, n0)
    assert np.all(np.isfinite(mean))
    assert_spd(cov)


@FAST
@given(seed=seeds, K=st.integers(1, 10), nx=st.integers(1, 5), nu=st.integers(1, 3))
def test_a_controller_round_trips_through_theta(seed, K, nx, nu):
    ctl = rand_controller(np.random.default_rng(seed), K, nx, nu)
    back = LinearGaussianController.from_theta(ctl.to_theta(), K, nx, nu)
    for a, b in ((ctl.F, back.F), (ctl.e, back.e), (ctl.chol, back.chol)):
        np.testing.assert_array_equal(a, b)
    assert_spd(back.cov)


@FAST
@given(seed=seeds, K=st.integers(1, 8), nx=st.integers(1, 4), nu=st.integers(1, 3), step=st.floats(1e-3, 1.0))
def test_kl_is_zero_from_itself_and_grows_along_a_ray(seed, K, nx, nu, step):
    rng = np.random.default_rng(seed)
    A = np.eye(nx) + 0.2 * rng.standard_normal((K, nx, nx))
    B, c = rng.standard_normal((K, nx, nu)), rng.standard_normal((K, nx))
    W = np.stack([rand_pd(rng, nx, 0.1, 0.01) for _ in range(K)])
    prev = rand_controller(rng, K, nx, nu)
    m1, P1 = rng.standard_normal(nx), rand_pd(rng, nx)
    np.testing.assert_allclose(kl_per_step(A, B, c, W, prev, prev, m1, P1), 0.0, atol=1e-10)
    # along a ray of means the KL of each step is the Mahalanobis term: it scales as step²
    de = rng.standard_normal((K, nu))
    kl = lambda t: kl_per_step(A, B, c, W, prev.with_params(e=prev.e + t * de), prev, m1, P1)  # noqa: E731
    np.testing.assert_allclose(kl(2 * step), 4 * kl(step), rtol=1e-8, atol=1e-12)
    assert np.all(kl(step) > 0)


@settings(max_examples=10, deadline=None)
@given(seed=seeds, K=st.integers(2, 6), nx=st.integers(1, 3), nu=st.integers(1, 2), N=st.integers(1, 3))
def test_the_exact_hessian_is_symmetric_and_its_gradient_matches_the_filter(seed, K, nx, nu, N):
    rng = np.random.default_rng(seed)
    model, ctl = rand_model(rng, K, nx, nu, 1), rand_controller(rng, K, nx, nu)
    y = rng.standard_normal((N, K, 1))
    L, g, H = filter_hessian(K, nx, nu, 1)(ctl, model, y)
    np.testing.assert_array_equal(H, H.T)
    direction = rng.standard_normal(g.size)
    h = 1e-6
    Lf = lambda t: np.sum(kalman_filter(closed_loop(model, LinearGaussianController.from_theta(  # noqa: E731
        ctl.to_theta() + t * direction, K, nx, nu)), y, model.x1_mean, model.x1_cov).loglik)
    assert abs(L - Lf(0.0)) < 1e-9 * max(1.0, abs(L))
    fd = (Lf(h) - Lf(-h)) / (2 * h)
    assert abs(fd - g @ direction) < 1e-5 * max(1.0, abs(fd))
