"""Dynamics fitting (SPEC §2): NIW posterior, GMM prior, noise-aware identification, robustness.

References are independent computations: direct formulas from raw samples, ordinary least
squares, the numeric Kalman smoother of the inference package for the symbolic likelihood,
finite differences, and the known truth of simulated systems and of the point mass.
"""

from __future__ import annotations

import importlib
import json

import numpy as np
import pytest

from emgps_casadi.controllers import LinearGaussianController
from emgps_casadi.dynamics import (
    DynamicsFitter,
    DynamicsSettings,
    GMMPrior,
    bcls_fit,
    condition_gaussian,
    cost_channel_values,
    dynamics_tuples,
    em_fit,
    fit_dynamics,
    identify,
    ipopt_fit,
    joint_from_conditional,
    naive_fit,
    niw_posterior,
    smooth_states,
    with_exploration,
)
from emgps_casadi.dynamics.likelihood import (
    identification_loglik_function,
    pack_identification_data,
    pack_theta,
    unpack_theta,
)
from emgps_casadi.envs import PointMass, exact_linear_dynamics, proportional_controller
from emgps_casadi.inference import kalman_smoother, pack_lgssm, symbolic_lgssm_loglik
from emgps_casadi.inference.lgssm import LGSSM, TVLGModel
from emgps_casadi.errors import UsageError
from emgps_casadi.rollouts import Trajectories, sample_rollouts

BETA = 0.01  # cost-channel scale of the simulated systems (the default of DynamicsSettings)


# -- a known linear time-varying system with a linear cost channel -------------------------------

NX, NU, KS = 2, 1, 8


def ltv_truth():
    """Return the true ``Ad, Bd, cd, Ay, By, cy, Σ^P`` (with ``Σ^yd ≠ 0``) of the test system."""
    k = np.arange(KS)
    A = np.zeros((KS, NX, NX))
    A[:, 0, 0], A[:, 0, 1] = 1.0, 0.1
    A[:, 1, 0], A[:, 1, 1] = -0.2 * (1 + 0.5 * np.sin(k)), 0.9 - 0.05 * k / KS
    B = np.zeros((KS, NX, NU))
    B[:, 0, 0], B[:, 1, 0] = 0.05, 0.5 + 0.2 * np.cos(k)
    c = np.stack([0.1 * np.sin(k), -0.1 + 0.02 * k], axis=1)
    Ay = np.stack([0.5 + 0.1 * k / KS, -0.3 * np.ones(KS)], axis=1)[:, None, :]
    By = 0.2 * np.ones((KS, 1, NU))
    cy = np.linspace(-1.0, 1.0, KS)[:, None]
    L = np.array([[0.15, 0.0, 0.0], [0.05, 0.2, 0.0], [0.05, -0.05, 0.1]])
    Sig = np.stack([L @ L.T * (1 + 0.3 * np.cos(kk)) for kk in k])
    return A, B, c, Ay, By, cy, Sig


def simulate_ltv(M, measurement_variance, seed, truth=None, gain=-0.5, exploration=1.0) -> Trajectories:
    """Return ``M`` rollouts of the test system under feedback on the *measured* state."""
    A, B, c, Ay, By, cy, Sig = ltv_truth() if truth is None else truth
    K = A.shape[0]
    rng = np.random.default_rng(seed)
    x = np.zeros((M, K + 1, NX))
    obs = np.zeros_like(x)
    u = np.zeros((M, K, NU))
    y = np.zeros((M, K))
    x[:, 0] = rng.normal([1.0, 0.0], 1.0, size=(M, NX))
    obs[:, 0] = x[:, 0] + np.sqrt(measurement_variance) * rng.standard_normal((M, NX))
    for k in range(K):
        u[:, k] = gain * obs[:, k, :1] + 0.2 + np.sqrt(exploration) * rng.standard_normal((M, NU))
        n = rng.multivariate_normal(np.zeros(NX + 1), Sig[k], size=M)
        x[:, k + 1] = x[:, k] @ A[k].T + u[:, k] @ B[k].T + c[k] + n[:, :NX]
        y[:, k] = (x[:, k] @ Ay[k].T + u[:, k] @ By[k].T + cy[k] + n[:, NX:])[:, 0]
        obs[:, k + 1] = x[:, k + 1] + np.sqrt(measurement_variance) * rng.standard_normal((M, NX))
    Y = -y / BETA  # so that the "linear" cost channel -β·Y is exactly the linear output y
    return Trajectories(
        states=x, observations=obs, actions=u, costs=Y, observed_costs=np.exp(-BETA * Y), condition=np.zeros(M, int)
    )


def ti_truth():
    """A time-invariant version of the test system (for the EM/IPOPT comparisons)."""
    A, B, c, Ay, By, cy, Sig = ltv_truth()
    return tuple(np.broadcast_to(a[0], a.shape).copy() for a in (A, B, c, Ay, By, cy, Sig))


def model_errors(model: TVLGModel, truth) -> dict:
    A, B, c, Ay, By, cy, Sig = truth
    return {
        "A": np.abs(model.Ad - A).max(), "B": np.abs(model.Bd - B).max(), "c": np.abs(model.cd - c).max(),
        "Sigma": np.abs(model.Sigma_P - Sig).max(), "Ay": np.abs(model.Ay - Ay).max(),
    }


def assert_spd(M, what):
    M = np.asarray(M)
    np.testing.assert_allclose(M, np.swapaxes(M, -1, -2), atol=1e-12, err_msg=f"{what} not symmetric")
    assert np.linalg.eigvalsh(M).min() > 0, f"{what} not positive definite"


def assert_valid_model(model: TVLGModel):
    for name in ("Ad", "Bd", "Ay", "By", "cd", "cy", "Sigma_P", "x1_mean", "x1_cov"):
        assert np.all(np.isfinite(getattr(model, name))), name
    assert_spd(model.Sigma_P, "Sigma_P")
    assert_spd(model.x1_cov, "x1_cov")


# -- NIW posterior and conditioning (SPEC §2.2–2.3) ----------------------------------------------


def test_niw_posterior_matches_direct_formulas():
    rng = np.random.default_rng(0)
    M, K, D = 7, 3, 5
    samples = rng.normal(size=(M, K, D)) * [1, 2, 0.5, 3, 1]
    mu0 = rng.normal(size=(K, D))
    L0 = np.stack([np.cov(rng.normal(size=(D, 20))) for _ in range(K)])
    k0, n0 = 2.5, 1.5
    mean_hat = samples.mean(0)
    cov_hat = np.einsum("mki,mkj->kij", samples - mean_hat, samples - mean_hat) / M
    mean, cov = niw_posterior(mean_hat, cov_hat, M, mu0, L0, k0, n0)
    for k in range(K):
        t = samples[:, k]
        # Direct: sums over samples, SPEC §2.2 written out term by term.
        w_hat = sum(t) / M
        S = sum(np.outer(ti - w_hat, ti - w_hat) for ti in t)
        d = w_hat - mu0[k]
        np.testing.assert_allclose(mean[k], (k0 * mu0[k] + sum(t)) / (k0 + M), rtol=1e-12)
        expected = (k0 * L0[k] + S + k0 * M / (k0 + M) * np.outer(d, d)) / (M + n0)
        np.testing.assert_allclose(cov[k], expected, rtol=1e-12)


def test_conditioning_is_least_squares_and_inverts_joint():
    rng = np.random.default_rng(1)
    n, nz, nzeta = 4000, 3, 2
    Z = rng.normal(size=(n, nz)) @ rng.normal(size=(nz, nz))
    Atrue, ctrue = rng.normal(size=(nzeta, nz)), rng.normal(size=nzeta)
    zeta = Z @ Atrue.T + ctrue + 0.3 * rng.normal(size=(n, nzeta))
    X = np.hstack([Z, zeta])
    A, c, S = condition_gaussian(X.mean(0), np.cov(X.T, bias=True), nz)
    # Reference: ordinary least squares with an intercept, residual covariance (biased).
    design = np.hstack([Z, np.ones((n, 1))])
    coef, *_ = np.linalg.lstsq(design, zeta, rcond=None)
    res = zeta - design @ coef
    np.testing.assert_allclose(A, coef[:nz].T, atol=1e-10)
    np.testing.assert_allclose(c, coef[nz], atol=1e-10)
    np.testing.assert_allclose(S, res.T @ res / n, atol=1e-10)
    mean, cov = joint_from_conditional(X.mean(0)[:nz], np.cov(Z.T, bias=True), A, c, S)
    np.testing.assert_allclose(mean, X.mean(0), atol=1e-10)
    np.testing.assert_allclose(cov, np.cov(X.T, bias=True), atol=1e-10)


# -- the GMM prior (SPEC §2.1) ---------------------------------------------------------------


def test_gmm_prior_weights_and_moments():
    tr = simulate_ltv(30, 0.05, seed=2)
    tuples = dynamics_tuples(tr.observations, tr.actions, cost_channel_values(tr.costs))
    prior = GMMPrior(min_samples_per_cluster=20, seed=0).fit(tuples)
    pm = prior.per_step(tuples)
    D = tuples.shape[2]
    assert pm.mean.shape == (KS, D) and pm.cov.shape == (KS, D, D)
    np.testing.assert_allclose(pm.weights.sum(axis=1), 1.0, atol=1e-12)
    assert np.all(pm.weights >= 0)
    assert np.all(prior.weights_ >= prior.min_weight / 1.0 - 1e-12)
    np.testing.assert_allclose(prior.weights_.sum(), 1.0)
    # Direct computation of SPEC §2.1 at one step.
    k, w = 3, pm.weights[3]
    mu = sum(wf * m for wf, m in zip(w, prior.means_))
    Lam = sum(wf * (C + np.outer(m - mu, m - mu)) for wf, m, C in zip(w, prior.means_, prior.covariances_))
    np.testing.assert_allclose(pm.mean[k], mu, atol=1e-10)
    np.testing.assert_allclose(pm.cov[k], Lam, atol=1e-9)
    assert_spd(pm.cov, "prior covariance")


def test_gmm_prior_buffer_and_warm_start():
    prior = GMMPrior(buffer_length=2, min_samples_per_cluster=20, seed=0)
    sizes = []
    for seed in range(3):
        tr = simulate_ltv(20, 0.05, seed=seed)
        prior.fit(dynamics_tuples(tr.observations, tr.actions, cost_channel_values(tr.costs)))
        sizes.append(prior.n_points_)
    assert sizes == [20 * KS, 40 * KS, 40 * KS]  # the buffer keeps two iterations
    assert prior._gmm.warm_start


# -- the identification likelihood: symbolic vs numeric (SPEC §2.5, §4) ---------------------------


@pytest.mark.parametrize("nx,nu,K,N", [(2, 1, 6, 3), (4, 2, 5, 2)])
def test_symbolic_identification_loglik_equals_kalman_smoother(nx, nu, K, N):
    rng = np.random.default_rng(3)
    A = np.eye(nx) + 0.1 * rng.normal(size=(nx, nx))
    B, c = 0.3 * rng.normal(size=(nx, nu)), 0.1 * rng.normal(size=nx)
    Lq, Lp = 0.2 * rng.normal(size=(nx, nx)), rng.normal(size=(nx, nx))
    Q, P1 = Lq @ Lq.T + 0.01 * np.eye(nx), Lp @ Lp.T + 0.1 * np.eye(nx)
    m1 = rng.normal(size=nx)
    R = np.diag(rng.uniform(0.1, 0.5, size=nx))
    obs, act = rng.normal(size=(N, K + 1, nx)), rng.normal(size=(N, K, nu))
    theta = pack_theta(A, B, c, Q, m1, P1)
    for got, want in zip(unpack_theta(theta, nx, nu), (A, B, c, Q, m1, P1)):
        np.testing.assert_allclose(got, want, atol=1e-12)
    f = identification_loglik_function(nx, nu, K, N, R)
    Y, U = pack_identification_data(obs, act)
    ll_sym = float(f(theta, Y, U))
    # Numeric reference: the inference package's smoother on the padded identification LGSSM,
    # built here by hand (C = I, known R, a dummy last transition with zero input).
    lgssm = LGSSM(
        A=np.broadcast_to(A, (K + 1, nx, nx)), b=np.broadcast_to(c, (K + 1, nx)),
        C=np.broadcast_to(np.eye(nx), (K + 1, nx, nx)), d=np.zeros((K + 1, nx)),
        Q=np.broadcast_to(Q, (K + 1, nx, nx)), R=np.broadcast_to(R, (K + 1, nx, nx)), S=np.zeros((K + 1, nx, nx)),
        B=np.broadcast_to(B, (K + 1, nx, nu)), D=np.zeros((K + 1, nx, nu)),
    )
    u_pad = np.concatenate([act, np.zeros((N, 1, nu))], axis=1)
    ll_num = kalman_smoother(lgssm, obs, m1, P1, u=u_pad).loglik.sum()
    np.testing.assert_allclose(ll_sym, ll_num, rtol=1e-11)
    # The generic symbolic LGSSM graph of the inference package on the same LGSSM: the
    # specialised graph is that likelihood, restructured for a cheap exact Hessian.
    generic = symbolic_lgssm_loglik(K + 1, nx, nx, nu, N)
    Ug = pack_identification_data(obs, u_pad)[1]
    ll_gen = float(generic(pack_lgssm(lgssm), Y, Ug, m1, P1))
    np.testing.assert_allclose(ll_sym, ll_gen, rtol=1e-11)
    np.testing.assert_allclose(smooth_states(A, B, c, Q, m1, P1, R, obs, act).loglik.sum(), ll_num, rtol=1e-12)
    # Exact gradient against central differences.
    import casadi as ca

    th = ca.MX.sym("th", theta.size)
    grad = ca.Function("g", [th], [ca.gradient(f(th, Y, U), th)])(theta).full().ravel()
    h = 1e-6
    for i in rng.choice(theta.size, size=6, replace=False):
        e = np.zeros_like(theta)
        e[i] = h
        fd = (float(f(theta + e, Y, U)) - float(f(theta - e, Y, U))) / (2 * h)
        np.testing.assert_allclose(grad[i], fd, rtol=1e-5, atol=1e-5)


# -- EM and IPOPT on the same likelihood ----------------------------------------------------------


def test_em_monotone_and_agrees_with_ipopt():
    truth = ti_truth()
    tr = simulate_ltv(40, 0.05, seed=4, truth=truth)
    R = 0.05 * np.eye(NX)
    init = naive_fit(tr.observations, tr.actions, R)
    em = em_fit(tr.observations, tr.actions, R, init, max_iterations=3000, tolerance=1e-6)
    ip = ipopt_fit(tr.observations, tr.actions, R, init)
    hist = em.history
    assert np.all(np.diff(hist) >= -1e-8 * np.abs(hist[:-1])), "EM log-likelihood decreased"
    assert ip.converged and ip.n_iter < 60, ip.n_iter
    assert em.n_iter > 2 * ip.n_iter, (em.n_iter, ip.n_iter)
    assert ip.loglik >= em.loglik - 1e-2
    np.testing.assert_allclose(np.c_[em.A, em.B, em.c], np.c_[ip.A, ip.B, ip.c], atol=5e-3)
    np.testing.assert_allclose(em.Q, ip.Q, atol=5e-3)
    print(f"\nEM {em.n_iter} iterations, {em.wall_time:.2f} s; IPOPT {ip.n_iter} iterations, {ip.wall_time:.2f} s")


def test_bcls_is_consistent_and_naive_is_not():
    """BCLS error shrinks like 1/√M with no bias left at the standard-error level; naive plateaus.

    Per-entry RMS error of ``[A B]`` over 24 datasets at ϖ = 0.3 (measured: 0.026, 0.013,
    0.0060, 0.0036 at M = 50, 200, 800, 3200, a log-log slope of -0.48), against the naive
    fit's error of about 0.24 at every M.
    """
    truth = ti_truth()
    T = np.c_[truth[0][0], truth[1][0]]
    R = 0.3 * np.eye(NX)
    sizes, seeds = (50, 200, 800, 3200), 24
    rms, naive_err, z_bias = [], [], None
    for M in sizes:
        est, nv = [], []
        for seed in range(seeds):
            tr = simulate_ltv(M, 0.3, seed=1000 * M + seed, truth=truth, exploration=2.0)
            b = bcls_fit(tr.observations, tr.actions, R, with_loglik=False)
            n = naive_fit(tr.observations, tr.actions, R, with_loglik=False)
            est.append(np.c_[b.A, b.B])
            nv.append(np.abs(np.c_[n.A, n.B] - T).max())
        est = np.array(est)
        rms.append(np.sqrt(np.mean((est - T) ** 2, axis=0)).mean())
        naive_err.append(np.mean(nv))
        # Bias of the mean estimate in units of its standard error.
        z_bias = np.abs(est.mean(axis=0) - T) / (est.std(axis=0) / np.sqrt(seeds))
    slope = np.polyfit(np.log(sizes), np.log(rms), 1)[0]
    naive_slope = np.polyfit(np.log(sizes), np.log(naive_err), 1)[0]
    print(f"\nBCLS rms by M {dict(zip(sizes, np.round(rms, 4).tolist()))}, slope {slope:.2f}; "
          f"naive {dict(zip(sizes, np.round(naive_err, 3).tolist()))}, slope {naive_slope:.2f}; max z of bias {z_bias.max():.2f}")
    assert -0.65 < slope < -0.35, slope  # consistency at the parametric rate (1/√M: -0.5)
    assert z_bias.max() < 4.0, z_bias  # at M = 3200 no bias is visible above the noise
    assert rms[-1] < 0.05 * naive_err[-1], (rms, naive_err)
    assert abs(naive_slope) < 0.15, naive_slope  # negative control: an inconsistent fit does not improve


# -- convergence on a known time-varying system -------------------------------------------------


def test_time_varying_fit_converges_like_one_over_sqrt_m():
    truth = ltv_truth()
    settings = DynamicsSettings(measurement_variance=0.05, tv_iterations=10, prior_strength=5.0)
    sizes = (50, 200, 800)
    errs = {M: [model_errors(fit_dynamics(simulate_ltv(M, 0.05, seed=s), None, settings), truth)
                for s in range(2)] for M in sizes}
    mean = {M: {k: np.mean([e[k] for e in errs[M]]) for k in errs[M][0]} for M in sizes}
    print("\nmax abs error by M:", {M: {k: round(float(v), 4) for k, v in mean[M].items()} for M in sizes})
    for name in ("A", "B", "c", "Sigma", "Ay"):
        e = [mean[M][name] for M in sizes]
        assert e[0] > e[1] > e[2], (name, e)
        # 16x the data: 1/√M predicts a factor 4; allow 2.5..8 (prior bias shrinks like 1/M).
        assert 2.5 < e[0] / e[2] < 8.0, (name, e)
    naive = DynamicsSettings(measurement_variance=0.05, method="naive")
    e_naive = model_errors(fit_dynamics(simulate_ltv(800, 0.05, seed=0), None, naive), truth)
    assert e_naive["A"] > 2 * mean[800]["A"]  # the naive fit stays biased however large M is


def test_small_m_prior_backed_fit_beats_the_best_per_step_ridge():
    """With M = 3 < D rollouts the prior pools the time steps; per-step regression cannot.

    The competitor is per-step ridge regression with its penalty chosen *on the truth* from a
    grid (an oracle no real fit has), so regularisation alone cannot explain the gap; what the
    prior-backed fit adds is the pooling. Measured over 8 datasets: mean absolute error of
    ``A_k`` 0.068 against 0.317 for the oracle ridge.
    """
    truth = ltv_truth()
    M = 3  # below the tuple dimension 2·nx + nu + 1 = 6
    settings = DynamicsSettings(measurement_variance=0.05)
    penalties = np.logspace(-3, 2, 21)
    e_fit, e_ridge = [], []
    for seed in range(5):
        tr = simulate_ltv(M, 0.05, seed=10 + seed)
        model = fit_dynamics(tr, GMMPrior(min_samples_per_cluster=10), settings)
        assert_valid_model(model)
        errors = []
        for lam in penalties:
            Ak = []
            for k in range(KS):
                Z = np.hstack([tr.observations[:, k], tr.actions[:, k], np.ones((M, 1))])
                P = lam * np.diag([1.0] * (NX + NU) + [0.0])  # the intercept is not penalised
                coef = np.linalg.solve(Z.T @ Z + P + 1e-12 * np.eye(NX + NU + 1), Z.T @ tr.observations[:, k + 1])
                Ak.append(coef[:NX].T)
            errors.append(np.abs(np.array(Ak) - truth[0]).mean())
        e_fit.append(np.abs(model.Ad - truth[0]).mean())
        e_ridge.append(min(errors))
    print(f"\nM = 3: prior-backed fit {np.mean(e_fit):.3f}, oracle per-step ridge {np.mean(e_ridge):.3f}")
    assert np.mean(e_fit) < 0.5 * np.mean(e_ridge), (e_fit, e_ridge)


# -- the point mass at the task's noise (SPEC §1, §2.5) -----------------------------------------


def point_mass_data(measurement_variance, M, exploration, seed, gain=4.0):
    """Rollouts under proportional feedback on the noisy position, ``u = -gain (p̃ - p*) + η``."""
    env = PointMass(noise=measurement_variance)
    ctl = proportional_controller(env.task, gain=gain, variance=exploration)
    return env, sample_rollouts(env, ctl, [0], M, seed=seed)


def coefficients(model: TVLGModel, A0, B0):
    """Return the position coefficients and the relative error of the non-zero input ones."""
    A, B = model.Ad.mean(0), model.Bd.mean(0)
    nz = np.abs(B0) > 1e-9
    return A[0, 0], A[1, 1], np.max(np.abs(B[nz] / B0[nz] - 1))


@pytest.mark.parametrize(
    "measurement_variance,M,exploration",
    [(0.3, 50, 0.5), (0.3, 20, 2.0), (0.03, 10, 0.5)],
    ids=["w0.3-M50", "w0.3-M20-s2", "w0.03-M10"],
)
def test_point_mass_noise_aware_vs_naive(measurement_variance, M, exploration):
    rows = []
    for seed in range(3):
        env, tr = point_mass_data(measurement_variance, M, exploration, seed)
        A0, B0, _ = exact_linear_dynamics(env.task)
        aware, report = fit_dynamics(tr, None, DynamicsSettings.for_task(env.task), return_report=True)
        naive = fit_dynamics(tr, None, DynamicsSettings.for_task(env.task, method="naive"))
        assert_valid_model(aware)
        # The latent path ran (ϖ > 0), converged by IPOPT's criterion, and took no fallback.
        assert (report.method_requested, report.method_used) == ("latent-ipopt", "latent-ipopt"), report
        assert report.converged and 0 < report.n_iter < 100 and report.events == (), report
        rows.append(coefficients(aware, A0, B0) + coefficients(naive, A0, B0))
    rows = np.array(rows)
    print(f"\nϖ={measurement_variance} M={M} s={exploration}: per dataset (A00, A11, max rel. err of B) noise-aware | naive")
    for r in rows:
        print(f"  {r[0]:.3f} {r[1]:.3f} {r[2]:.2f} | {r[3]:.3f} {r[4]:.3f} {r[5]:.2f}")
    med = np.median(rows, axis=0)
    assert abs(med[0] - 1) < 0.1 and abs(med[1] - 1) < 0.1, med  # position coefficients
    assert med[2] < 0.2, med  # input coefficients within 20 %
    assert abs(med[3] - 1) > 0.3  # the naive position coefficient is far off


# -- robustness ---------------------------------------------------------------------------------


def test_constant_dimensions_and_tiny_samples():
    tr = simulate_ltv(6, 0.05, seed=6)
    # A constant action dimension (no exploration in it) and an exactly measured run with a
    # constant state dimension: GPS issue #24 turned these into NaNs.
    u = np.concatenate([tr.actions, np.full(tr.actions.shape, 0.7)], axis=2)
    const_u = Trajectories(tr.states, tr.observations, u, tr.costs, tr.observed_costs, tr.condition)
    for prior in (None, GMMPrior(min_samples_per_cluster=10)):
        for method in ("latent-ipopt", "latent-em"):  # the latent paths, at ϖ > 0
            model, report = fit_dynamics(const_u, prior, DynamicsSettings(0.05, method=method), return_report=True)
            assert_valid_model(model)
            assert report.method_used == method, report
    obs = tr.states.copy()
    obs[..., 1] = 3.0
    const_x = Trajectories(obs, obs, tr.actions, tr.costs, tr.observed_costs, tr.condition)
    assert_valid_model(fit_dynamics(const_x, GMMPrior(min_samples_per_cluster=10), DynamicsSettings(0.0, method="naive")))
    for M in (1, 2):
        small = simulate_ltv(M, 0.05, seed=7)
        for method in ("latent-ipopt", "naive", "bcls"):
            assert_valid_model(fit_dynamics(small, None, DynamicsSettings(0.05, method=method)))


@pytest.mark.parametrize("field,value", [("observations", np.nan), ("actions", np.inf), ("costs", -np.inf)])
def test_non_finite_data_names_rollout_and_step(field, value):
    tr = simulate_ltv(4, 0.05, seed=8)
    arrays = {f: getattr(tr, f).copy() for f in ("states", "observations", "actions", "costs", "observed_costs")}
    arrays[field][2, 5] = value
    bad = Trajectories(condition=tr.condition, **arrays)
    with pytest.raises(ValueError, match=rf"{field}.*rollout \(sample\) 2, time step 5"):
        fit_dynamics(bad, None, DynamicsSettings(0.05))


def test_settings_validation_and_round_trip():
    with pytest.raises(ValueError, match="method"):
        DynamicsSettings(0.3, method="kalman")
    with pytest.raises(ValueError, match="cost_channel"):
        DynamicsSettings(0.3, cost_channel="log")
    with pytest.raises(ValueError, match="buffer_lenght"):
        DynamicsSettings(0.3).replace(buffer_lenght=3)
    with pytest.raises(ValueError, match="bogus"):
        DynamicsSettings.from_dict({"measurement_variance": 0.3, "bogus": 1})
    with pytest.raises(ValueError, match="measurement_variance"):
        DynamicsSettings(-1.0)
    with pytest.raises(ValueError, match="settings"):
        fit_dynamics(simulate_ltv(3, 0.05, seed=0))
    s = DynamicsSettings((0.1, 0.2), method="latent-em", prior_strength=3.0)
    assert DynamicsSettings.from_dict(json.loads(json.dumps(s.to_dict()))) == s
    np.testing.assert_allclose(s.measurement_covariance(2), np.diag([0.1, 0.2]))
    env = PointMass(noise=0.03)
    assert DynamicsSettings.for_task(env.task).measurement_variance == 0.03
    assert DynamicsSettings.for_task(PointMass(noise_mode="initial").task).measurement_variance == 0.0


def test_cost_channel_transforms():
    Y = np.array([0.0, 100.0, 5000.0])
    np.testing.assert_allclose(cost_channel_values(Y, "linear", 0.01), [0.0, -1.0, -50.0])
    np.testing.assert_allclose(cost_channel_values(Y, "exp", 0.01), np.exp([0.0, -1.0, -50.0]))
    with pytest.raises(ValueError, match="cost_channel.*'log'.*linear, exp"):
        cost_channel_values(Y, "log")
    tr = simulate_ltv(20, 0.05, seed=9)
    costs = 800.0 + np.abs(tr.costs)
    big = Trajectories(tr.states, tr.observations, tr.actions, costs, tr.observed_costs, tr.condition)
    m_exp = fit_dynamics(big, None, DynamicsSettings(0.05, cost_channel="exp", cost_scale=1.0))
    assert_valid_model(m_exp)  # y = exp(-Y) underflows to exactly 0: a constant channel, still defined
    assert np.all(np.abs(m_exp.Ay) < 1e-6)


def test_with_exploration_raises_the_covariance_floor():
    ctl = LinearGaussianController.constant(5, 4, 2, variance=0.1)
    out = with_exploration(ctl, 2.0)
    np.testing.assert_allclose(out.cov, np.broadcast_to(2.0 * np.eye(2), (5, 2, 2)))
    np.testing.assert_array_equal(out.F, ctl.F)


def test_dynamics_fitter_buffers_and_warm_starts():
    settings = DynamicsSettings(0.05, buffer_length=2, gmm_min_samples_per_cluster=20)
    fitter = DynamicsFitter(settings)
    from emgps_casadi.dynamics.identification import naive_fit
    from emgps_casadi.dynamics.latent import model_loglik

    kw = dict(min_variance=settings.min_variance, regularization=settings.regularization)
    pooled, batches, previous = [], [], None
    for seed in range(3):
        batches.append(simulate_ltv(20, 0.05, seed=20 + seed, truth=ti_truth()))
        fitter.fit(batches[-1])
        assert_valid_model(fitter.model_)
        pooled.append(fitter.report_["n_pooled"])
        ident = fitter.fit_report_.identified
        assert fitter.report_["iterations"] == ident.n_iter
        # the solve started from the previous identification (warm start), the first from the naive fit:
        # its starting log-likelihood on the pooled rollouts is that model's
        obs = np.concatenate([b.observations for b in batches[-2:]])
        act = np.concatenate([b.actions for b in batches[-2:]])
        R = settings.measurement_covariance(obs.shape[2])
        start = previous if previous is not None else naive_fit(obs, act, R, with_loglik=False, **kw)
        assert ident.history[0] == pytest.approx(model_loglik(start, R, obs, act), rel=1e-12)
        if previous is not None:
            assert abs(ident.history[0] - model_loglik(naive_fit(obs, act, R, **kw), R, obs, act)) > 1e-3
        previous = ident
    assert pooled == [20, 40, 40]
    assert fitter.report_["prior"] == "gmm" and fitter.report_["cost_channel"] == "linear"


# -- fit reports: every fallback is recorded, nothing is relabelled --------------------------------


def duplicated_action_data(seed=6):
    """Rollouts whose second action dimension copies the first: singular normal equations."""
    tr = simulate_ltv(6, 0.05, seed=seed)
    u = np.concatenate([tr.actions, tr.actions], axis=2)
    return Trajectories(tr.states, tr.observations, u, tr.costs, tr.observed_costs, tr.condition)


@pytest.mark.parametrize("method", ["latent-ipopt", "latent-em", "bcls"])
def test_noise_free_request_runs_and_says_naive(method):
    tr = simulate_ltv(20, 0.0, seed=30)
    model, report = fit_dynamics(tr, None, DynamicsSettings(0.0, method=method), return_report=True)
    reference = fit_dynamics(tr, None, DynamicsSettings(0.0, method="naive"))
    assert (report.method_requested, report.method_used) == (method, "naive")
    assert any("measurement_variance = 0" in e and "naive" in e for e in report.events), report.events
    np.testing.assert_array_equal(model.Ad, reference.Ad)  # it is the naive fit


def test_ipopt_iteration_cap_is_a_reported_setting():
    tr = simulate_ltv(30, 0.3, seed=31, truth=ti_truth(), exploration=2.0)
    R = 0.3 * np.eye(NX)
    start = naive_fit(tr.observations, tr.actions, R)
    capped = identify(tr.observations, tr.actions, DynamicsSettings(0.3, ipopt_max_iterations=1))
    assert not capped.converged and capped.n_iter == 1 and capped.iteration_cap == 1
    assert any("Maximum_Iterations_Exceeded" in e and "cap 1" in e for e in capped.events), capped.events
    # The label says what the numbers are: IPOPT's iterate only if it beat its start.
    assert (capped.method == "latent-ipopt") == (capped.loglik >= start.loglik)
    full = identify(tr.observations, tr.actions, DynamicsSettings(0.3))
    assert full.converged and full.iteration_cap == 500 and full.events == ()
    assert full.loglik > capped.loglik


def test_failed_ipopt_keeps_the_start_under_its_own_name(monkeypatch):
    identify_module = importlib.import_module("emgps_casadi.dynamics.identification")

    class Diverged:
        """A solver whose run ends far below its start (as a failed restoration phase can)."""

        def __call__(self, x0, p, lbx):
            return {"x": x0 + 5.0 * (lbx == -np.inf)}

        def stats(self):
            return {"return_status": "Restoration_Failed", "success": False, "iter_count": 7}

    monkeypatch.setattr(identify_module, "_solver", lambda *args: Diverged())
    tr = simulate_ltv(20, 0.3, seed=32, truth=ti_truth(), exploration=2.0)
    model, report = fit_dynamics(tr, None, DynamicsSettings(0.3), return_report=True)
    start = naive_fit(tr.observations, tr.actions, 0.3 * np.eye(NX))
    ident = report.identified
    assert (report.method_requested, report.method_used) == ("latent-ipopt", "naive")
    assert not report.converged and report.n_iter == 7
    assert any("Restoration_Failed" in e for e in report.events), report.events
    assert any("kept the start, a naive fit" in e for e in report.events), report.events
    np.testing.assert_allclose(ident.A, start.A, atol=1e-12)
    np.testing.assert_allclose(ident.loglik, start.loglik, rtol=1e-12)


def naive_regression(tr):
    """Return the regressors ``[x̃_k, u_k, 1]`` and targets ``x̃_{k+1}`` of the naive fit."""
    N, K, nu = tr.actions.shape
    Z = np.concatenate([tr.observations[:, :-1].reshape(N * K, -1), tr.actions.reshape(N * K, -1),
                        np.ones((N * K, 1))], axis=1)
    return Z, tr.observations[:, 1:].reshape(N * K, -1)


def test_singular_normal_equations_fall_back_to_minimum_norm_and_say_so():
    tr = duplicated_action_data()
    model, report = fit_dynamics(tr, None, DynamicsSettings(0.05, method="naive", regularization=0.0),
                                 return_report=True)
    assert_valid_model(model)
    # Exactly duplicated columns are rank-deficient on any BLAS kernel, at every time step.
    assert any(e.startswith("naive: the normal equations are singular") for e in report.events), report.events
    assert not any("ill-conditioned" in e for e in report.events), report.events
    K = tr.actions.shape[1]
    assert any(e.startswith("per-step posterior conditioning") and f"singular at entries {list(range(K))} of {K}" in e
               for e in report.events), report.events
    # Independent reference: the minimum-norm least-squares solution on the same regressors.
    Z, X1 = naive_regression(tr)
    coef, *_ = np.linalg.lstsq(Z, X1, rcond=None)
    ident = report.identified
    np.testing.assert_allclose(np.c_[ident.A, ident.B, ident.c], coef.T, atol=1e-8)
    np.testing.assert_allclose(ident.B[:, 0], ident.B[:, 1], atol=1e-10)  # minimum norm splits B evenly
    clean = fit_dynamics(simulate_ltv(6, 0.05, seed=6), None, DynamicsSettings(0.05, method="naive"),
                         return_report=True)[1]
    assert clean.events == ()  # negative control: well-posed data records nothing


def test_nearly_collinear_regressors_are_ill_conditioned_not_singular():
    """Negative control of the singular case: a full-rank but ill-conditioned regression."""
    tr = simulate_ltv(6, 0.05, seed=6)
    # σ_max/σ_min of the normal equations ≈ 2e12: two decades above the ill-conditioned
    # threshold (1e10) and below the rank tolerance 1/(48·eps) ≈ 9e13.
    jitter = 3e-6 * np.random.default_rng(0).standard_normal(tr.actions.shape)
    tr = Trajectories(tr.states, tr.observations, np.concatenate([tr.actions, tr.actions + jitter], axis=2),
                      tr.costs, tr.observed_costs, tr.condition)
    Z, X1 = naive_regression(tr)
    s = np.linalg.svd(Z.T @ Z / len(Z), compute_uv=False)
    assert 1e11 < s[0] / s[-1] < 1e13, s
    model, report = fit_dynamics(tr, None, DynamicsSettings(0.05, method="naive", regularization=0.0),
                                 return_report=True)
    assert_valid_model(model)
    assert report.events == ("naive: the normal equations are ill-conditioned; the solve may be inaccurate",)
    # The unique least-squares solution, not the minimum-norm one (which would differ by O(1)):
    # the normal equations lose about cond·eps ≈ 4e-4 of it.
    coef, *_ = np.linalg.lstsq(Z, X1, rcond=None)
    ident = report.identified
    err = np.abs(np.c_[ident.A, ident.B, ident.c] - coef.T).max() / np.abs(coef).max()
    assert err < 1e-2, err
    truncated = coef.T @ np.linalg.pinv(Z.T @ Z, rcond=1e-10) @ (Z.T @ Z)  # coef without its weak direction
    assert np.abs(truncated - coef.T).max() / np.abs(coef).max() > 0.1  # the check can tell them apart


def test_em_converged_means_its_own_criterion(monkeypatch):
    tr = simulate_ltv(20, 0.05, seed=33, truth=ti_truth())
    R = 0.05 * np.eye(NX)
    init = naive_fit(tr.observations, tr.actions, R)
    capped = em_fit(tr.observations, tr.actions, R, init, max_iterations=3)
    assert not capped.converged and capped.n_iter == 3 and capped.iteration_cap == 3
    assert any("iteration cap max_iterations = 3" in e for e in capped.events), capped.events
    done = em_fit(tr.observations, tr.actions, R, init, tolerance=1e-3)
    gain = done.history[-1] - done.history[-2]
    assert done.converged and 0 <= gain < 1e-3 and done.events == (), (gain, done.events)
    # A falling log-likelihood (what the eigenvalue floor can cause) is not convergence: an
    # M-step that inflates Q makes the second iteration worse than the first.
    module = importlib.import_module("emgps_casadi.dynamics.identification")
    mstep = module.em_mstep

    def worse(*args, **kw):
        A, B, c, Q, m1, P1 = mstep(*args, **kw)
        return A, B, c, 100.0 * Q, m1, P1

    monkeypatch.setattr(module, "em_mstep", worse)
    fell = em_fit(tr.observations, tr.actions, R, init)
    assert fell.history[1] < fell.history[0] and fell.n_iter == 1
    assert not fell.converged and any("log-likelihood fell" in e for e in fell.events), fell.events
    assert fell.loglik == fell.history[0]  # the best model visited, the start
    np.testing.assert_array_equal(fell.Q, init.Q)


def test_gmm_non_convergence_is_recorded_and_the_report_is_json():
    settings = DynamicsSettings(0.05, gmm_max_iter=1, gmm_min_samples_per_cluster=10)
    fitter = DynamicsFitter(settings).fit(simulate_ltv(20, 0.05, seed=34))
    assert not fitter.prior_.converged_
    assert any(e.startswith("GMM prior: stopped at max_iter = 1") for e in fitter.fit_report_.events)
    record = json.loads(json.dumps(fitter.report_))
    assert record == fitter.fit_report_.to_dict()
    assert record["method_requested"] == record["method_used"] == "latent-ipopt"
    assert record["converged"] is True and record["iteration_cap"] == 500
    assert record["events"] == list(fitter.fit_report_.events) and record["n_rollouts"] == 20
    relaxed = DynamicsFitter(settings.replace(gmm_max_iter=500)).fit(simulate_ltv(20, 0.05, seed=34))
    assert relaxed.prior_.converged_ and not any("GMM" in e for e in relaxed.report_["events"])


@pytest.mark.parametrize("method", ["latent-ipopt", "bcls"])
def test_a_fit_on_identical_rollouts_survives_and_says_what_happened(method):
    """Fault injection: every rollout the same (no excitation across rollouts) is fitted, not a crash."""
    import dataclasses

    from emgps_casadi.config import Task

    task = Task(horizon=10)
    env = PointMass(task)
    traj = sample_rollouts(env, proportional_controller(task), [0], 1, seed=0)
    same = dataclasses.replace(traj, **{f.name: np.repeat(getattr(traj, f.name), 6, axis=0)
                                        for f in dataclasses.fields(traj)})
    # the maximum-likelihood fit: the point mass's process-noise prior makes even this solve converge
    mle = {"process_noise_prior_strength": 0.0} if method == "latent-ipopt" else {}
    fitter = DynamicsFitter(DynamicsSettings.for_task(task, method=method, **mle)).fit(same)
    model = fitter.model_
    for M in (model.Ad, model.Bd, model.cd, model.Sigma_P):
        assert np.all(np.isfinite(M))
    assert np.all(np.linalg.eigvalsh(model.Sigma_P) > 0)
    report = fitter.report_
    assert report["method_requested"] == report["method_used"] == method
    if method == "latent-ipopt":
        # Six copies of one rollout: IPOPT does not meet its tolerance (it takes tens of iterations
        # on varied rollouts) and stops at its cap; the fit is kept and the report says so.
        cap = DynamicsSettings.for_task(task).ipopt_max_iterations
        assert report["converged"] is False
        assert report["iterations"] == report["iteration_cap"] == cap == 500
        assert report["events"] == [f"latent-ipopt: IPOPT stopped unconverged (Maximum_Iterations_Exceeded) "
                                    f"after {cap} iterations (cap {cap})"]
    else:
        # bcls is one closed-form solve: nothing iterates, nothing to report.
        assert report["converged"] is True
        assert report["iterations"] == report["iteration_cap"] == 0
        assert report["events"] == []


def test_the_gmm_prior_records_its_fallbacks():
    from emgps_casadi.dynamics.prior import GMMPrior

    rng = np.random.default_rng(0)
    tuples = rng.standard_normal((20, 5, 3))
    prior = GMMPrior(max_clusters=4, min_samples_per_cluster=10, min_weight=0.99, seed=0).fit(tuples)
    assert len(prior.weights_) == 1  # no component weighs 0.99: the heaviest alone is kept …
    assert any(e.startswith("no component reached min_weight = 0.99") for e in prior.events_)  # … and said
    real = prior._responsibilities

    def unclaimed_step_2(points):  # step 2's points owned by dropped components only
        r = real(points).reshape(20, 5, -1).copy()
        r[:, 2] = 0.0
        return r.reshape(100, -1)

    prior._responsibilities = unclaimed_step_2
    moments = prior.per_step(tuples)
    np.testing.assert_allclose(moments.weights[2], prior.weights_)  # the fallback: the global weights …
    assert any(e.startswith("steps [2]: their points belong only to dropped components") for e in prior.events_)
    prior._responsibilities = real
    prior.per_step(tuples)
    assert not any(e.startswith("steps ") for e in prior.events_)
    clean = GMMPrior(max_clusters=4, min_samples_per_cluster=10, seed=0).fit(tuples)
    clean.per_step(tuples)
    assert clean.events_ == []


def test_the_fit_on_the_applied_actions_recovers_a_clipped_system():
    """Beyond its bounds the point mass follows the clipped actions, so a linear model holds for those:
    with exact states (ϖ = 0) least squares on them recovers the closed form of SPEC §1, while the fit on
    the planned actions (GPS's) cannot (``DynamicsSettings.fit_actions``)."""
    from emgps_casadi.config import Task

    env = PointMass(Task().replace(physics__action_limit=3.0), noise=0.0)
    tr = sample_rollouts(env, proportional_controller(env.task, gain=0.2, variance=4.0), [0], 20, seed=3)
    assert 0.1 < np.mean(tr.applied != tr.actions) < 0.6  # clipped often, not always
    A0, B0, _ = exact_linear_dynamics(env.task)
    errors = {}
    for fit_actions in ("applied", "planned"):
        model = fit_dynamics(tr, None, DynamicsSettings(0.0, method="naive", regularization=0.0, fit_actions=fit_actions))
        errors[fit_actions] = max(np.max(np.abs(model.Ad - A0)), np.max(np.abs(model.Bd - B0)))
    assert errors["applied"] < 1e-10
    assert errors["planned"] > 0.1
    with pytest.raises(UsageError, match="fit_actions: unknown value 'clipped'"):
        DynamicsSettings(0.0, fit_actions="clipped")
