"""EM trajectory optimisation on fixed models (SPEC §5–7): monotonicity, closed forms, Hessians."""

import numpy as np
import pytest

from emgps_casadi.controllers import LinearGaussianController
from emgps_casadi.costs import QuadraticCost
from emgps_casadi.em import EMSettings, EMTrajectoryOptimizer, ecm_gains, mstep_solver, predicted_cost_to_go
from emgps_casadi.em.closed_form import action_moments, state_action_expected_loglik, state_action_mstep
from emgps_casadi.em.information import clip_unit_interval, information_sigma_block
from emgps_casadi.em.observations import make_observations, quadratic_pseudo_model, sample_lgssm
from emgps_casadi.inference import (
    closed_loop,
    expected_loglik,
    expected_moments,
    kalman_smoother,
    symbolic_inference,
)
from random_problems import rand_model

K, NX, NU, NY = 4, 3, 2, 1



def random_controller(rng, K=K, nx=NX, nu=NU, variance=0.5):
    return LinearGaussianController.constant(K, nx, nu, variance=variance).with_params(
        F=0.3 * rng.normal(size=(K, nu, nx)), e=rng.normal(size=(K, nu))
    )


def small_cost(nx=NX, nu=NU):
    return QuadraticCost(np.diag([1.0, 0.5, 0.0][:nx]), 0.1 * np.eye(nu), np.ones(nx), np.zeros(nu))


@pytest.fixture(scope="module")
def exact_feedback(problem):
    """The same problem with a controller that sees the true state (where the closed forms hold)."""
    model, ctl, y = problem
    return model.replace(measurement_variance=0.0), ctl, y


@pytest.fixture(scope="module")
def problem():
    rng = np.random.default_rng(0)
    model = rand_model(rng, K, NX, NU, NY)
    ctl = random_controller(rng)
    y = sample_lgssm(closed_loop(model, random_controller(rng)), model.x1_mean, model.x1_cov, rng, n=6)
    return model, ctl, y


@pytest.mark.parametrize("mode", ["quadratic", "target", "data", "simulated"])
@pytest.mark.parametrize("update", ["information", "mstep", "trace-constrained"])
def test_loglik_never_decreases_on_a_fixed_model(problem, mode, update):
    model, ctl, y = problem
    opt = EMTrajectoryOptimizer(small_cost(), EMSettings.paper(mode=mode, covariance_update=update))
    _, hist = opt.fit(model, ctl, y=y, iterations=20)
    L0, L1 = hist.column("loglik"), hist.column("loglik_new")
    tol = 1e-9 * np.maximum(1.0, np.abs(L0))
    assert np.all(L1 >= L0 - tol), f"likelihood fell: {np.min(L1 - L0)}"
    if mode != "simulated":  # the same Y every iteration: the chain itself is monotone
        np.testing.assert_allclose(L0[1:], L1[:-1], rtol=1e-10, atol=1e-9)
    # the ECM guarantee of the raw M-step, before the safeguard that would replace a worse result
    aux0 = hist.column("aux_before")
    assert np.all(hist.column("aux_mstep") >= aux0 - 1e-8 * np.maximum(1.0, np.abs(aux0)))
    assert not any(e.startswith("mstep-rejected") for it in hist for e in it.events)
    if update == "information":
        # Theorem VI.4 (reconstructed) holds for the clipped update itself (‖clip 𝓘_Σ‖ ≤ 1) …
        full = hist.column("accepted").astype(bool)
        assert np.all(hist.column("trace_sum")[full] <= hist.column("trace_sum_before")[full] * (1 + 1e-9) + 1e-12)
        # … and whenever a back-off towards the M-step's Σ makes Σ tr Σ grow, the history says so
        grew = hist.column("trace_sum") > hist.column("trace_sum_before") * (1 + 1e-9) + 1e-12
        flagged = np.array([any(e.startswith("theorem-VI.4") for e in it.events) for it in hist])
        np.testing.assert_array_equal(grew, flagged)


def test_monotone_with_inverse_wishart_prior(problem):
    model, ctl, y = problem
    opt = EMTrajectoryOptimizer(small_cost(), EMSettings.paper(mode="data", iw_prior_dof=3.0, iw_prior_scale=0.2))
    _, hist = opt.fit(model, ctl, y=y, iterations=15)
    assert np.all(hist.column("loglik_new") >= hist.column("loglik") - 1e-9 * np.abs(hist.column("loglik")))


@pytest.mark.parametrize("mode", ["data", "quadratic"])
def test_ipopt_with_fixed_covariance_equals_weighted_least_squares(exact_feedback, mode):
    model, ctl, y = exact_feedback
    prob = make_observations(mode, model, small_cost(), y)
    sm = kalman_smoother(closed_loop(prob.model, ctl), prob.y, model.x1_mean, model.x1_cov)
    mom = expected_moments(sm, prob.y)
    solver = mstep_solver(K, NX, NU, prob.model.ny)
    theta, stats = solver.solve(ctl.to_theta(), solver.params(prob.model, mom), chol_floor=1e-3, fix_covariance=True)
    assert stats["success"]
    ref = ecm_gains(prob.model, ctl, mom).to_theta()
    np.testing.assert_allclose(theta, ref, rtol=0, atol=1e-8)


@pytest.mark.parametrize("mode", ["data", "quadratic"])
def test_state_action_ipopt_equals_closed_form(exact_feedback, mode):
    """With the actions latent too, the IPOPT M-step equals the closed-form M-step."""
    model, ctl, y = exact_feedback
    prob = make_observations(mode, model, small_cost(), y)
    sm = kalman_smoother(closed_loop(prob.model, ctl), prob.y, model.x1_mean, model.x1_cov)
    mom = expected_moments(sm, prob.y)
    solver = mstep_solver(K, NX, NU, prob.model.ny, latent="state-action")
    params = solver.params(prob.model, action_moments=action_moments(prob.model, ctl, mom))
    theta, stats = solver.solve(ctl.to_theta(), params, chol_floor=1e-6)
    assert stats["success"]
    np.testing.assert_allclose(theta, state_action_mstep(prob.model, ctl, mom).to_theta(), rtol=0, atol=1e-8)


def test_state_action_kernel_with_measurement_noise(problem):
    """With ϖ > 0 the u-latent kernel equals its NumPy twin, and the closed form refuses."""
    model, ctl, y = problem
    assert np.all(model.measurement_variance > 0)
    sm = kalman_smoother(closed_loop(model, ctl), y, model.x1_mean, model.x1_cov)
    mom = expected_moments(sm, y)
    am = action_moments(model, ctl, mom)
    solver = mstep_solver(K, NX, NU, NY, latent="state-action")
    params = solver.params(model, action_moments=am)
    assert solver.objective(ctl.to_theta(), params) == pytest.approx(state_action_expected_loglik(model, ctl, am), rel=1e-12)
    theta, stats = solver.solve(ctl.to_theta(), params, chol_floor=1e-3)
    assert stats["success"] and stats["objective"] > solver.objective(ctl.to_theta(), params)
    with pytest.raises(ValueError, match="measurement_variance = 0"):
        state_action_mstep(model, ctl, mom)
    with pytest.raises(ValueError, match="measurement_variance = 0"):
        ecm_gains(model, ctl, mom)


def test_ipopt_hessian_equals_finite_differences_of_the_auxiliary(problem):
    model, ctl, y = problem
    sm = kalman_smoother(closed_loop(model, ctl), y, model.x1_mean, model.x1_cov)
    mom = expected_moments(sm, y)
    solver = mstep_solver(K, NX, NU, NY)
    params = solver.params(model, mom)
    rng = np.random.default_rng(5)
    theta = ctl.to_theta() + 0.05 * rng.normal(size=ctl.to_theta().size)
    # the Hessian of the Lagrangian IPOPT evaluates (objective -𝓛, weight 1, no active constraint)
    hess_l = solver.solver.get_function("nlp_hess_l")
    H_ipopt = -np.asarray(hess_l(theta, params, 1.0, np.zeros(K)))
    H_ipopt = np.triu(H_ipopt) + np.triu(H_ipopt, 1).T

    def aux(th):  # the NumPy twin of 𝓛, independent of the CasADi graph
        return expected_loglik(model, LinearGaussianController.from_theta(th, K, NX, NU), mom)

    n, h = theta.size, 1e-4
    H_fd = np.empty((n, n))
    E = np.eye(n) * h
    for i in range(n):
        for j in range(i, n):
            H_fd[i, j] = H_fd[j, i] = (
                aux(theta + E[i] + E[j]) - aux(theta + E[i] - E[j]) - aux(theta - E[i] + E[j]) + aux(theta - E[i] - E[j])
            ) / (4 * h * h)
    scale = np.abs(H_fd).max()
    np.testing.assert_allclose(H_ipopt, H_fd, rtol=0, atol=1e-5 * scale)
    np.testing.assert_allclose(solver.hessian(theta, params), H_fd, rtol=0, atol=1e-5 * scale)


def test_information_matrix_in_unit_interval_at_a_converged_point():
    """At a stationary point of EM the eigenvalues of 𝓘 = I - I_com⁻¹ I_obs lie in [0, 1] (SPEC §7)."""
    rng = np.random.default_rng(2)
    k, nx, nu, ny = 2, 2, 1, 3  # three output channels: identifiable, so EM converges
    model = rand_model(rng, k, nx, nu, ny, noise=1.0)
    truth = random_controller(rng, K=k, nx=nx, nu=nu, variance=0.8)
    y = sample_lgssm(closed_loop(model, truth), model.x1_mean, model.x1_cov, rng, n=200)
    opt = EMTrajectoryOptimizer(small_cost(nx, nu), EMSettings.paper(mode="data", covariance_update="mstep", chol_floor=1e-3))
    theta_star, hist = opt.fit(model, random_controller(rng, K=k, nx=nx, nu=nu), y=y, iterations=300)
    assert hist[-1].loglik_new - hist[-1].loglik < 1e-8  # converged
    sm = kalman_smoother(closed_loop(model, theta_star), y, model.x1_mean, model.x1_cov)
    solver = mstep_solver(k, nx, nu, ny)
    params = solver.params(model, expected_moments(sm, y))
    th = theta_star.to_theta()
    sym = symbolic_inference(k, nx, nu, ny, N=y.shape[0])
    H_obs_cols = np.asarray(sym.loglik_hess_cov(*sym.inputs(th, model, y)))
    I_sigma = information_sigma_block(solver.hessian(th, params), H_obs_cols, solver.sigma_index)
    eig = np.linalg.eigvals(I_sigma)
    assert np.abs(eig.imag).max() < 1e-8
    assert eig.real.min() > -1e-6 and eig.real.max() < 1 + 1e-6, eig


def test_clip_unit_interval():
    rng = np.random.default_rng(3)
    M = rng.normal(size=(5, 5)) * 3
    C = clip_unit_interval(M)
    w = np.linalg.eigvalsh(C)
    np.testing.assert_allclose(C, C.T)
    assert w.min() >= -1e-12 and w.max() <= 1 + 1e-12


def test_predicted_cost_to_go_matches_monte_carlo():
    rng = np.random.default_rng(4)
    model = rand_model(rng, K, NX, NU, NY, noise=0.05, measurement_variance=0.2)
    ctl = random_controller(rng, variance=0.3)
    cost = small_cost()
    V = predicted_cost_to_go(model, ctl, cost)
    n = 200_000
    x = model.x1_mean + rng.normal(size=(n, NX)) @ np.linalg.cholesky(model.x1_cov).T
    total = np.zeros(n)
    for k in range(K):
        x_meas = x + np.sqrt(0.2) * rng.normal(size=x.shape)
        u = x_meas @ ctl.F[k].T + ctl.e[k] + rng.normal(size=(n, NU)) @ ctl.chol[k]
        total += cost.value(x, u)
        w = rng.multivariate_normal(np.zeros(NX), model.Sigma_P[k, :NX, :NX], size=n)
        x = x @ model.Ad[k].T + u @ model.Bd[k].T + model.cd[k] + w
    assert V == pytest.approx(total.mean(), rel=5e-3)


def test_quadratic_pseudo_observations_carry_the_cost():
    """log N(z_k; L_k [x; u], I/(2t)) differs from -t·Y(x, u) by a constant (soc-em-math-notes G2)."""
    rng = np.random.default_rng(6)
    cost = QuadraticCost(np.diag([1.0, 1.0, 0.0, 0.0]), 5e-5 * np.eye(2), [5.0, 20.0, 0.0, 0.0], [0.0, 0.0])
    t = 3.0
    model = rand_model(rng, K, 4, 2, 1)
    pseudo, z = quadratic_pseudo_model(model, cost, t)
    assert pseudo.ny == 4  # rank(Qx) + rank(Qu): the zero-weight velocities give no channel
    vals = []
    for _ in range(5):
        x, u = rng.normal(size=4) * 5, rng.normal(size=2) * 5
        r = z[0] - (pseudo.Ay[0] @ x + pseudo.By[0] @ u)
        vals.append(-t * r @ r + t * cost.value(x, u))
    np.testing.assert_allclose(np.ptp(vals), 0.0, atol=1e-8)
    np.testing.assert_allclose(pseudo.Sigma_P[:, 4:, 4:], np.broadcast_to(np.eye(4) / (2 * t), (K, 4, 4)))


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(mode="targets"), "mode: unknown value"),
        (dict(covariance_update="fisher"), "covariance_update: unknown value"),
        (dict(latent="action"), "latent: unknown value"),
        (dict(chol_floor=0.0), "chol_floor: must be a positive number"),
        (dict(inner_iterations=0), "inner_iterations: must be an integer"),
    ],
)
def test_settings_errors(kwargs, match):
    with pytest.raises(ValueError, match=match):
        EMSettings(**kwargs)
    with pytest.raises(ValueError, match="unknown EM setting"):
        EMSettings().replace(bogus=1)


def test_data_mode_needs_data(problem):
    model, ctl, _ = problem
    opt = EMTrajectoryOptimizer(small_cost(), EMSettings.paper(mode="data"))
    with pytest.raises(ValueError, match="needs the rollouts' cost channel"):
        opt.fit(model, ctl, iterations=1)
    with pytest.raises(ValueError, match=r"^y_data: must be finite, got NaN or infinite values \(first at index \(0, 1, 0\)\)"):
        opt.fit(model, ctl, y=np.array([[[0.0], [np.nan], [0.0], [0.0]]]), iterations=1)


# -- every safeguard fires when it must, and the history says so -------------------------------
def test_a_worse_mstep_result_is_replaced_and_recorded(problem, monkeypatch):
    from emgps_casadi.em.mstep import MStepSolver

    model, ctl, y = problem
    real = MStepSolver.solve

    def broken(self, theta0, params, *a, **kw):  # an M-step that lands somewhere worse
        theta, st = real(self, theta0, params, *a, **kw)
        bad = theta0 + 0.5
        return bad, dict(st, objective=self.objective(bad, params))

    monkeypatch.setattr(MStepSolver, "solve", broken)
    opt = EMTrajectoryOptimizer(small_cost(), EMSettings.paper(mode="data", covariance_update="mstep"))
    new, hist = opt.fit(model, ctl, y=y, iterations=1)
    assert hist[0].aux_mstep < hist[0].aux_before  # the raw result broke the ECM guarantee …
    assert any(e.startswith("mstep-rejected") for e in hist[0].events)  # … was caught and recorded
    np.testing.assert_allclose(new.to_theta(), opt._floored(ctl).to_theta())


def test_an_mstep_that_stops_early_but_raises_the_objective_is_kept_and_recorded(problem):
    model, ctl, y = problem
    opt = EMTrajectoryOptimizer(small_cost(), EMSettings.paper(mode="data", covariance_update="mstep", ipopt_max_iterations=1))
    _, hist = opt.fit(model, ctl, y=y, iterations=1)
    rec = hist[0]
    assert rec.aux_mstep > rec.aux_before  # one IPOPT iteration already raised 𝓛 …
    assert any(e.startswith("mstep-unconverged: IPOPT stopped with Maximum_Iterations_Exceeded after 1 iterations")
               for e in rec.events), rec.events  # … and the stop is in the record
    full = EMTrajectoryOptimizer(small_cost(), EMSettings.paper(mode="data", covariance_update="mstep"))
    assert not any(e.startswith("mstep-unconverged") for e in full.fit(model, ctl, y=y, iterations=1)[1][0].events)


def test_a_harmful_information_update_backs_off_and_is_recorded(problem, monkeypatch):
    import emgps_casadi.em.optimizer as optimizer_module

    model, ctl, y = problem
    real = optimizer_module.information_update

    def inflated(*a, **kw):  # an update that blows Σ up, so the likelihood falls
        upd = real(*a, **kw)
        return upd._replace(sigma=upd.sigma * 50.0)

    monkeypatch.setattr(optimizer_module, "information_update", inflated)
    opt = EMTrajectoryOptimizer(small_cost(), EMSettings.paper(mode="data"))
    _, hist = opt.fit(model, ctl, y=y, iterations=1)
    it = hist[0]
    assert it.accepted is False and it.step < 1.0
    assert any(e.startswith("information-update-") for e in it.events)
    assert it.loglik_new >= it.loglik - 1e-9 * abs(it.loglik)


def test_a_failing_newton_step_falls_back_to_the_em_step(problem, monkeypatch):
    import emgps_casadi.em.optimizer as optimizer_module

    model, ctl, y = problem
    real = optimizer_module.levenberg_marquardt

    def stuck(theta0, *a, **kw):  # Newton that gets nowhere
        res = real(theta0, *a, **kw)
        return res._replace(theta=np.asarray(theta0, float).copy(), loglik=-np.inf)

    monkeypatch.setattr(optimizer_module, "levenberg_marquardt", stuck)
    opt = EMTrajectoryOptimizer(small_cost(), EMSettings(cost_weight=1.0))
    _, hist = opt.fit(model, ctl, iterations=1)
    it = hist[0]
    assert it.newton["decision"] == "em"
    assert any(e.startswith("newton-fallback") for e in it.events)
    assert it.loglik_new > it.loglik  # the ECM step still made progress
    assert it.aux_mstep >= it.aux_before  # the raw M-step kept the ECM guarantee


def test_noise_aware_paper_rule_is_monotone(problem):
    """The paper's iteration with the noise-aware closed loop (ϖ > 0 in every test model)."""
    model, ctl, y = problem
    assert np.all(model.measurement_variance > 0)
    opt = EMTrajectoryOptimizer(small_cost(), EMSettings.paper(mode="data", noise_aware=True, covariance_update="mstep"))
    _, hist = opt.fit(model, ctl, y=y, iterations=10)
    assert np.all(hist.column("loglik_new") >= hist.column("loglik") - 1e-9 * np.abs(hist.column("loglik")))
    assert all(it.events == [] for it in hist)


def test_settings_from_dict_and_rule_pairing():
    s = EMSettings.from_dict({"cost_weight": 0.1, "newton_steps": 3})
    assert s.cost_weight == 0.1 and s.newton_steps == 3 and s.step_rule == "newton"
    assert EMSettings.from_dict(EMSettings.paper().to_dict()) == EMSettings.paper()
    with pytest.raises(ValueError, match="does not go with step_rule"):
        EMSettings(covariance_update="information")
    with pytest.raises(ValueError, match="unknown EM setting"):
        EMSettings.from_dict({"temprature": 0.1})
