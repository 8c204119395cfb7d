"""Numeric Kalman filter, RTS smoother and EM statistics against independent references (SPEC §4–§5).

References: a dense joint-Gaussian conditioning of the whole trajectory (small K), pykalman
(``S = 0``), and a direct evaluation of the expected complete-data log-likelihood from the
dense posterior.
"""

import numpy as np
import pytest

from emgps_casadi.inference import (
    LGSSM,
    closed_loop,
    expected_loglik,
    expected_moments,
    kalman_filter,
    kalman_smoother,
)
from random_problems import rand_pd, rand_lgssm, rand_model, rand_controller

LOG_2PI = np.log(2 * np.pi)


# -- random problems ------------------------------------------------------------------------------


# -- the dense reference --------------------------------------------------------------------------
def dense_joint(lg: LGSSM, m1, P1, u=None):
    """Return mean and covariance of ``[x_1..x_{K+1}, y_1..y_K]`` built from the base noise.

    The trajectory is an affine map of ``ν = [x_1; w_1; v_1; ...; w_K; v_K]`` whose covariance is
    ``blockdiag(P1, Π_1, .., Π_K)``: no recursion is involved.
    """
    K, nx, ny = lg.K, lg.nx, lg.ny
    n_nu = nx + K * (nx + ny)
    Snu = np.zeros((n_nu, n_nu))
    Snu[:nx, :nx] = P1
    mnu = np.zeros(n_nu)
    mnu[:nx] = m1
    for k in range(K):
        o = nx + k * (nx + ny)
        Snu[o:o + nx + ny, o:o + nx + ny] = np.block([[lg.Q[k], lg.S[k]], [lg.S[k].T, lg.R[k]]])
    Mx = np.zeros((K + 1, nx, n_nu))
    cx = np.zeros((K + 1, nx))
    Mx[0, :, :nx] = np.eye(nx)
    My = np.zeros((K, ny, n_nu))
    cy = np.zeros((K, ny))
    for k in range(K):
        o = nx + k * (nx + ny)
        uk_x = lg.B[k] @ u[k] if u is not None else 0.0
        uk_y = lg.D[k] @ u[k] if u is not None else 0.0
        My[k] = lg.C[k] @ Mx[k]
        My[k][:, o + nx:o + nx + ny] += np.eye(ny)
        cy[k] = lg.C[k] @ cx[k] + lg.d[k] + uk_y
        Mx[k + 1] = lg.A[k] @ Mx[k]
        Mx[k + 1][:, o:o + nx] += np.eye(nx)
        cx[k + 1] = lg.A[k] @ cx[k] + lg.b[k] + uk_x
    M = np.concatenate([Mx.reshape(-1, n_nu), My.reshape(-1, n_nu)])
    c = np.concatenate([cx.ravel(), cy.ravel()]) + M @ mnu
    return c, M @ Snu @ M.T


def dense_posterior(lg, y, m1, P1, u=None, n_obs=None):
    """Condition the states on ``y_1..y_{n_obs}``; return (mean [K+1, nx], cov [(K+1)nx, (K+1)nx], loglik)."""
    K, nx, ny = lg.K, lg.nx, lg.ny
    n_obs = K if n_obs is None else n_obs
    mu, Sig = dense_joint(lg, m1, P1, u)
    ix = np.arange((K + 1) * nx)
    iy = (K + 1) * nx + np.arange(n_obs * ny)
    r = y[:n_obs].ravel() - mu[iy]
    Syy = Sig[np.ix_(iy, iy)]
    Sxy = Sig[np.ix_(ix, iy)]
    gain = np.linalg.solve(Syy, Sxy.T).T
    mean = mu[ix] + gain @ r
    cov = Sig[np.ix_(ix, ix)] - gain @ Sxy.T
    loglik = -0.5 * (n_obs * ny * LOG_2PI + np.linalg.slogdet(Syy)[1] + r @ np.linalg.solve(Syy, r))
    return mean.reshape(K + 1, nx), cov, loglik


def block(cov, nx, i, j):
    return cov[i * nx:(i + 1) * nx, j * nx:(j + 1) * nx]


# -- tests ----------------------------------------------------------------------------------------
@pytest.mark.parametrize("K, nx, ny, nu, correlated", [
    (1, 2, 1, 0, True), (3, 2, 1, 0, True), (4, 3, 2, 0, True), (5, 2, 2, 1, True), (5, 3, 1, 2, False),
])
def test_smoother_equals_dense_conditioning(K, nx, ny, nu, correlated):
    rng = np.random.default_rng(10 * K + nx + ny + nu)
    lg = rand_lgssm(rng, K, nx, ny, nu, correlated)
    m1, P1 = rng.standard_normal(nx), rand_pd(rng, nx)
    y = rng.standard_normal((K, ny))
    u = rng.standard_normal((K, nu)) if nu else None
    res = kalman_smoother(lg, y, m1, P1, u=u)
    mean, cov, ll = dense_posterior(lg, y, m1, P1, u)
    np.testing.assert_allclose(res.means, mean, rtol=0, atol=1e-10)
    for k in range(K + 1):
        np.testing.assert_allclose(res.covs[k], block(cov, nx, k, k), rtol=0, atol=1e-10)
    for k in range(K):
        np.testing.assert_allclose(res.cross_covs[k], block(cov, nx, k + 1, k), rtol=0, atol=1e-10)
    assert res.loglik == pytest.approx(ll, abs=1e-10)
    # Filtered and predicted moments: conditioning on the prefixes y_1..y_k and y_1..y_{k-1}.
    for k in range(K + 1):
        mk, ck, _ = dense_posterior(lg, y, m1, P1, u, n_obs=min(k + 1, K))
        np.testing.assert_allclose(res.filtered_means[k], mk[k], atol=1e-10)
        np.testing.assert_allclose(res.filtered_covs[k], block(ck, nx, k, k), atol=1e-10)
        mp, cp, _ = dense_posterior(lg, y, m1, P1, u, n_obs=k)
        np.testing.assert_allclose(res.predicted_means[k], mp[k], atol=1e-10)
        np.testing.assert_allclose(res.predicted_covs[k], block(cp, nx, k, k), atol=1e-10)


def test_correlated_noise_matters():
    """Ignoring S (as the authors' scripts did, SPEC §3) must give a different posterior."""
    rng = np.random.default_rng(3)
    lg = rand_lgssm(rng, 4, 2, 1)
    lg0 = LGSSM(A=lg.A, b=lg.b, C=lg.C, d=lg.d, Q=lg.Q, R=lg.R, S=np.zeros_like(lg.S))
    m1, P1, y = np.zeros(2), np.eye(2), rng.standard_normal((4, 1))
    mean, _, ll = dense_posterior(lg, y, m1, P1)
    assert np.max(np.abs(kalman_smoother(lg0, y, m1, P1).means - mean)) > 1e-3
    assert kalman_smoother(lg, y, m1, P1).loglik == pytest.approx(ll, abs=1e-10)


def test_closed_loop_smoother_equals_dense():
    rng = np.random.default_rng(7)
    K, nx, nu, ny = 5, 4, 2, 1
    model, ctrl = rand_model(rng, K, nx, nu, ny), rand_controller(rng, K, nx, nu)
    lg = closed_loop(model, ctrl)
    assert np.max(np.abs(lg.S)) > 1e-3  # S̃ = Σ^dy + Bd Σ Byᵀ ≠ 0
    y = rng.standard_normal((K, ny))
    res = kalman_smoother(lg, y, model.x1_mean, model.x1_cov)
    mean, cov, ll = dense_posterior(lg, y, model.x1_mean, model.x1_cov)
    np.testing.assert_allclose(res.means, mean, atol=1e-10)
    assert res.loglik == pytest.approx(ll, abs=1e-10)


def test_batched_sequences_match_single_runs():
    rng = np.random.default_rng(11)
    K, nx, ny, nu, N = 4, 3, 2, 1, 3
    lg = rand_lgssm(rng, K, nx, ny, nu)
    Y = rng.standard_normal((N, K, ny))
    U = rng.standard_normal((N, K, nu))
    M1 = rng.standard_normal((N, nx))
    P1 = rand_pd(rng, nx)
    res = kalman_smoother(lg, Y, M1, P1, u=U)
    assert res.means.shape == (N, K + 1, nx) and res.covs.shape == (N, K + 1, nx, nx)
    assert res.cross_covs.shape == (N, K, nx, nx) and res.loglik.shape == (N,)
    for n in range(N):
        mean, cov, ll = dense_posterior(lg, Y[n], M1[n], P1, U[n])
        np.testing.assert_allclose(res.means[n], mean, atol=1e-10)
        np.testing.assert_allclose(res.covs[n, 2], block(cov, nx, 2, 2), atol=1e-10)
        assert res.loglik[n] == pytest.approx(ll, abs=1e-10)
    filt = kalman_filter(lg, Y, M1, P1, u=U)
    np.testing.assert_allclose(filt.filtered_means, res.filtered_means)
    np.testing.assert_allclose(filt.loglik, res.loglik)


def test_singular_initial_covariance():
    """``P^c = diag(0.1, 0.1, 0, 0)`` (SPEC §1) is PSD, not PD, and must be accepted."""
    rng = np.random.default_rng(5)
    lg = rand_lgssm(rng, 4, 4, 1)
    P1 = np.diag([0.1, 0.1, 0.0, 0.0])
    y, m1 = rng.standard_normal((4, 1)), rng.standard_normal(4)
    res = kalman_smoother(lg, y, m1, P1)
    mean, cov, ll = dense_posterior(lg, y, m1, P1)
    np.testing.assert_allclose(res.means, mean, atol=1e-10)
    np.testing.assert_allclose(res.covs[0], block(cov, 4, 0, 0), atol=1e-10)
    assert res.loglik == pytest.approx(ll, abs=1e-10)


def test_singular_predicted_covariance():
    """A deterministic state component makes ``P_{k+1|k}`` singular; the RTS gain uses a pseudo-inverse."""
    rng = np.random.default_rng(6)
    K, nx, ny = 4, 2, 1
    A = np.broadcast_to(np.array([[0.9, 0.2], [0.0, 1.0]]), (K, nx, nx))
    lg = LGSSM(A=A, b=rng.standard_normal((K, nx)), C=rng.standard_normal((K, ny, nx)), d=np.zeros((K, ny)),
               Q=np.broadcast_to(np.diag([0.5, 0.0]), (K, nx, nx)), R=np.full((K, ny, ny), 0.3),
               S=np.zeros((K, nx, ny)))
    P1 = np.diag([1.0, 0.0])
    y, m1 = rng.standard_normal((K, ny)), rng.standard_normal(nx)
    res = kalman_smoother(lg, y, m1, P1)
    assert np.linalg.eigvalsh(res.predicted_covs[2])[0] < 1e-12
    mean, cov, ll = dense_posterior(lg, y, m1, P1)
    np.testing.assert_allclose(res.means, mean, atol=1e-10)
    for k in range(K):
        np.testing.assert_allclose(res.cross_covs[k], block(cov, nx, k + 1, k), atol=1e-10)
    assert res.loglik == pytest.approx(ll, abs=1e-10)


def test_equals_pykalman_without_correlation():
    pykalman = pytest.importorskip("pykalman")
    rng = np.random.default_rng(2)
    K, nx, ny = 12, 3, 2
    lg = rand_lgssm(rng, K, nx, ny, correlated=False)
    m1, P1 = rng.standard_normal(nx), rand_pd(rng, nx)
    y = rng.standard_normal((K, ny))
    # pykalman indexes transitions t -> t+1 for t = 0..K-2 and has no state x_{K+1}.
    kf = pykalman.KalmanFilter(
        transition_matrices=lg.A[:-1], observation_matrices=lg.C,
        transition_covariance=lg.Q[:-1], observation_covariance=lg.R,
        transition_offsets=lg.b[:-1], observation_offsets=lg.d,
        initial_state_mean=m1, initial_state_covariance=P1,
    )
    means, covs = kf.smooth(y)
    fmeans, fcovs = kf.filter(y)
    res = kalman_smoother(lg, y, m1, P1)
    np.testing.assert_allclose(res.means[:K], means, atol=1e-9)
    np.testing.assert_allclose(res.covs[:K], covs, atol=1e-9)
    np.testing.assert_allclose(res.filtered_means[:K], fmeans, atol=1e-9)
    np.testing.assert_allclose(res.filtered_covs[:K], fcovs, atol=1e-9)
    # pykalman's loglikelihood() supports only a constant observation covariance.
    R0 = lg.R[0]
    lg_r = LGSSM(A=lg.A, b=lg.b, C=lg.C, d=lg.d, Q=lg.Q, R=np.broadcast_to(R0, lg.R.shape), S=lg.S)
    kf_r = pykalman.KalmanFilter(
        transition_matrices=lg.A[:-1], observation_matrices=lg.C,
        transition_covariance=lg.Q[:-1], observation_covariance=R0,
        transition_offsets=lg.b[:-1], observation_offsets=lg.d,
        initial_state_mean=m1, initial_state_covariance=P1,
    )
    assert kalman_filter(lg_r, y, m1, P1).loglik == pytest.approx(kf_r.loglikelihood(y), abs=1e-8)


def test_covariances_symmetric_psd():
    rng = np.random.default_rng(4)
    lg = rand_lgssm(rng, 30, 4, 1)
    res = kalman_smoother(lg, rng.standard_normal((30, 1)), np.zeros(4), np.eye(4))
    for arr in (res.covs, res.filtered_covs, res.predicted_covs):
        np.testing.assert_array_equal(arr, np.swapaxes(arr, 1, 2))
        assert np.linalg.eigvalsh(arr).min() > -1e-12


# -- EM statistics and the auxiliary function ----------------------------------------------------
def test_expected_moments_equal_dense_posterior():
    rng = np.random.default_rng(8)
    K, nx, ny, N = 4, 3, 1, 2
    lg = rand_lgssm(rng, K, nx, ny)
    m1, P1 = rng.standard_normal(nx), rand_pd(rng, nx)
    Y = rng.standard_normal((N, K, ny))
    mom = expected_moments(kalman_smoother(lg, Y, m1, P1), Y)
    assert mom.N == N and mom.Phi.shape == (K, nx + ny, nx + ny) and mom.Psi.shape == (K, nx + ny, nx + 1)
    Phi, Psi, S = np.zeros_like(mom.Phi), np.zeros_like(mom.Psi), np.zeros_like(mom.S)
    for n in range(N):
        mean, cov, _ = dense_posterior(lg, Y[n], m1, P1)
        for k in range(K):
            # Second moments of [x_k; x_{k+1}] straight from the joint posterior.
            E = lambda i, j: block(cov, nx, i, j) + np.outer(mean[i], mean[j])  # noqa: E731
            Phi[k] += np.block([[E(k + 1, k + 1), np.outer(mean[k + 1], Y[n, k])],
                                [np.outer(Y[n, k], mean[k + 1]), np.outer(Y[n, k], Y[n, k])]])
            Psi[k] += np.block([[E(k + 1, k), mean[k + 1][:, None]], [np.outer(Y[n, k], mean[k]), Y[n, k][:, None]]])
            S[k] += np.block([[E(k, k), mean[k][:, None]], [mean[k][None, :], np.ones((1, 1))]])
    np.testing.assert_allclose(mom.Phi, Phi, atol=1e-10)
    np.testing.assert_allclose(mom.Psi, Psi, atol=1e-10)
    np.testing.assert_allclose(mom.S, S, atol=1e-10)


def test_expected_moments_with_inputs():
    rng = np.random.default_rng(9)
    K, nx, ny, nu = 3, 2, 2, 1
    lg = rand_lgssm(rng, K, nx, ny, nu)
    y, u = rng.standard_normal((K, ny)), rng.standard_normal((K, nu))
    mom = expected_moments(kalman_smoother(lg, y, np.zeros(nx), np.eye(nx), u=u), y, u=u)
    assert mom.S.shape == (K, nx + nu + 1, nx + nu + 1) and mom.Psi.shape == (K, nx + ny, nx + nu + 1)
    np.testing.assert_allclose(mom.S[:, nx:nx + nu, nx:nx + nu], u[:, :, None] * u[:, None, :])
    np.testing.assert_allclose(mom.Psi[:, nx:, nx:nx + nu], y[:, :, None] * u[:, None, :])


def dense_expected_loglik(model, ctrl_eval, ctrl_post, Y):
    """``E[log p(x_2.., y | x_1; θ)]`` under the dense posterior at ``θ^i``, term by term (SPEC §5)."""
    K, nx, ny = model.K, model.nx, model.ny
    lg_eval, lg_post = closed_loop(model, ctrl_eval), closed_loop(model, ctrl_post)
    total = 0.0
    for y in Y:
        mean, cov, _ = dense_posterior(lg_post, y, model.x1_mean, model.x1_cov)
        X = mean.ravel()
        for k in range(K):
            # r = ζ_k - Γ z̄_k = H X + h: an affine function of the trajectory.
            H = np.zeros((nx + ny, (K + 1) * nx))
            H[:nx, (k + 1) * nx:(k + 2) * nx] = np.eye(nx)
            H[:nx, k * nx:(k + 1) * nx] = -lg_eval.A[k]
            H[nx:, k * nx:(k + 1) * nx] = -lg_eval.C[k]
            h = np.concatenate([-lg_eval.b[k], y[k] - lg_eval.d[k]])
            r = H @ X + h
            Err = H @ cov @ H.T + np.outer(r, r)
            Pi = np.block([[lg_eval.Q[k], lg_eval.S[k]], [lg_eval.S[k].T, lg_eval.R[k]]])
            total += -0.5 * ((nx + ny) * LOG_2PI + np.linalg.slogdet(Pi)[1] + np.trace(np.linalg.solve(Pi, Err)))
    return total


def test_expected_loglik_equals_dense_expectation():
    rng = np.random.default_rng(12)
    K, nx, nu, ny, N = 4, 3, 2, 1, 2
    model = rand_model(rng, K, nx, nu, ny)
    ctrl_i, ctrl = rand_controller(rng, K, nx, nu), rand_controller(rng, K, nx, nu)
    Y = rng.standard_normal((N, K, ny))
    mom = expected_moments(kalman_smoother(closed_loop(model, ctrl_i), Y, model.x1_mean, model.x1_cov), Y)
    assert expected_loglik(model, ctrl, mom) == pytest.approx(dense_expected_loglik(model, ctrl, ctrl_i, Y), abs=1e-9)
    assert expected_loglik(model, ctrl, mom, per_step=True).shape == (K,)


def test_em_lower_bound_inequality():
    """``𝓛(θ, θ^i) - 𝓛(θ^i, θ^i) ≤ L(θ) - L(θ^i)`` for any θ (the EM minorisation)."""
    rng = np.random.default_rng(13)
    K, nx, nu, ny = 5, 2, 1, 1
    model = rand_model(rng, K, nx, nu, ny)
    ctrl_i = rand_controller(rng, K, nx, nu)
    y = rng.standard_normal((K, ny))
    L = lambda c: kalman_filter(closed_loop(model, c), y, model.x1_mean, model.x1_cov).loglik  # noqa: E731
    mom = expected_moments(kalman_smoother(closed_loop(model, ctrl_i), y, model.x1_mean, model.x1_cov), y)
    Qi = expected_loglik(model, ctrl_i, mom)
    for _ in range(10):
        c = rand_controller(rng, K, nx, nu)
        assert expected_loglik(model, c, mom) - Qi <= L(c) - L(ctrl_i) + 1e-10


# -- bad input -----------------------------------------------------------------------------------
def test_bad_input_raises():
    rng = np.random.default_rng(0)
    lg = rand_lgssm(rng, 3, 2, 1)
    lgu = rand_lgssm(rng, 3, 2, 1, nu=1)
    y = rng.standard_normal((3, 1))
    m1, P1 = np.zeros(2), np.eye(2)
    with pytest.raises(ValueError, match="y must have shape"):
        kalman_smoother(lg, y[:2], m1, P1)
    with pytest.raises(ValueError, match="y: must be finite"):
        kalman_smoother(lg, np.where(np.arange(3)[:, None] == 1, np.nan, y), m1, P1)
    with pytest.raises(ValueError, match="positive semi-definite"):
        kalman_smoother(lg, y, m1, np.diag([1.0, -1.0]))
    with pytest.raises(ValueError, match="P1 is not symmetric"):
        kalman_smoother(lg, y, m1, np.array([[1.0, 0.5], [0.0, 1.0]]))
    with pytest.raises(ValueError, match="m1 must have shape"):
        kalman_smoother(lg, y, np.zeros(3), P1)
    with pytest.raises(ValueError, match="known inputs"):
        kalman_smoother(lgu, y, m1, P1)
    with pytest.raises(ValueError, match="no input matrices"):
        kalman_smoother(lg, y, m1, P1, u=np.zeros((3, 1)))
    with pytest.raises(ValueError, match="u: must be finite"):
        kalman_smoother(lgu, y, m1, P1, u=np.full((3, 1), np.nan))
    with pytest.raises(ValueError, match="u must have shape"):
        kalman_smoother(lgu, y, m1, P1, u=np.zeros((3, 2)))
