"""The Newton-accelerated EM step (SPEC §7b): against IPOPT on L_θ(Y), and on the exact point mass.

The exact-model checks are the acceptance test of SPEC §7b: from the noise-blind LQR and from the
weak drift controller, EM on the exact model (no refit) must reach the exact-model optimum —
its expected cost, its late gains and its success rate — while the paper's iteration does not.
"""

import casadi as ca
import numpy as np
import pytest

from emgps_casadi.dynamics.exact import exact_model
from emgps_casadi.em import EMSettings, EMTrajectoryOptimizer
from emgps_casadi.em.steps import levenberg_marquardt
from emgps_casadi.envs import PointMass, drift_controller
from emgps_casadi.inference import symbolic_inference
from emgps_casadi.evaluation.success_test import success
from emgps_casadi.rollouts import sample_rollouts
from emgps_casadi.evaluation.yardsticks import expected_cost, noise_blind_lqr
from random_problems import rand_model
from test_em import K, NU, NX, NY, random_controller, small_cost


def _ipopt_on_loglik(opt, model, controller):
    """Reference: IPOPT with the exact Hessian on L_θ(Y) over (F, e), Σ held at the planning floor."""
    s = opt.settings
    prob = opt.problem(model)
    pm, Y = prob.model, prob.y
    sym = symbolic_inference(pm.K, pm.nx, pm.nu, pm.ny, N=Y.shape[0])
    plan = controller.with_params(chol=np.broadcast_to(s.chol_floor * np.eye(pm.nu), (pm.K, pm.nu, pm.nu)).copy())
    theta0 = plan.to_theta()
    th = ca.MX.sym("theta", sym.n_theta)
    _, mod, Yp, m1, P1 = sym.inputs(theta0, pm, Y)
    f = -sym.loglik(th, mod, Yp, m1, P1)
    solver = ca.nlpsol("ref", "ipopt", {"x": th, "f": f}, {
        "print_time": False, "ipopt.print_level": 0, "ipopt.sb": "yes", "ipopt.tol": 1e-12,
        "ipopt.hessian_approximation": "exact"})
    lb, ub = np.full(theta0.size, -np.inf), np.full(theta0.size, np.inf)
    lb[sym.sigma_index] = ub[sym.sigma_index] = theta0[sym.sigma_index]
    sol = solver(x0=theta0, lbx=lb, ubx=ub)
    assert solver.stats()["success"]
    return np.asarray(sol["x"]).ravel(), -float(sol["f"]), sym.sigma_index


@pytest.mark.parametrize("noise_aware", [True, False])
def test_newton_rule_reaches_the_maximiser_ipopt_finds(noise_aware):
    rng = np.random.default_rng(11)
    model = rand_model(rng, K, NX, NU, NY)
    ctl = random_controller(rng)
    opt = EMTrajectoryOptimizer(small_cost(), EMSettings(cost_weight=1.0, chol_floor=0.3, noise_aware=noise_aware))
    theta_ref, L_ref, sig = _ipopt_on_loglik(opt, model, ctl)
    new, hist = opt.fit(model, ctl, iterations=6)
    L0, L1 = hist.column("loglik"), hist.column("loglik_new")
    assert np.all(L1 >= L0 - 1e-10 * np.abs(L0))  # monotone, with no safeguard firing
    assert all(it.events == [] for it in hist)
    assert hist[-1].loglik_new == pytest.approx(L_ref, rel=1e-10, abs=1e-9)
    mean = np.setdiff1d(np.arange(theta_ref.size), sig)
    np.testing.assert_allclose(new.to_theta()[mean], theta_ref[mean], rtol=0, atol=1e-6)
    # Newton's step was taken every iteration; the EM step ran only once Newton had converged
    # (no rise left), and then kept the ECM guarantee before any safeguard looked at it
    assert all(it.newton["decision"] == "newton" for it in hist)
    for it in hist:
        assert (it.aux_mstep is None) == (it.newton["loglik_em"] is None)
        if it.aux_mstep is not None:
            assert it.aux_mstep >= it.aux_before - 1e-9 * abs(it.aux_before)


def test_levenberg_marquardt_on_a_quadratic_is_one_newton_step():
    """On a concave quadratic the first step with μ → 0 lands on the maximiser, however badly scaled."""
    rng = np.random.default_rng(0)
    A = rng.normal(size=(6, 6))
    H = -(A @ A.T + 0.1 * np.eye(6))
    x_star = rng.normal(size=6)
    f = lambda x: 0.5 * (x - x_star) @ H @ (x - x_star)  # noqa: E731 (H is rebound below, f sees it)
    D = np.diag(10.0 ** rng.uniform(-3, 3, size=6))  # badly scaled parameters
    H = D @ H @ D
    res = levenberg_marquardt(np.zeros(6), np.arange(6), lambda x: (f(x), H @ (x - x_star), H), f, 1e-10, 3)
    np.testing.assert_allclose(res.theta, x_star, atol=1e-8)
    assert res.steps[0]["accepted"] and res.steps[0]["rho"] == pytest.approx(1.0, abs=1e-6)
    # what the step records: the condition of the Jacobi-scaled Hessian, the same as the unscaled
    # problem's (A Aᵀ + 0.1 I, Jacobi-scaled), and the scaled gradient's norm at the start
    P = A @ A.T + 0.1 * np.eye(6)
    d = np.sqrt(np.diag(P))
    lam = np.linalg.eigvalsh(P / np.outer(d, d))
    assert res.steps[0]["condition"] == pytest.approx(lam.max() / lam.min(), rel=1e-8)
    g0 = H @ (np.zeros(6) - x_star)
    assert res.steps[0]["grad_norm"] == pytest.approx(np.linalg.norm(g0 / np.sqrt(np.abs(np.diag(H)))), rel=1e-10)


def _check_against_oracle(task, oracle, ctl, cost_tol, success_min, n=600):
    ec = expected_cost(task, ctl, 0)
    assert ec <= oracle.expected_cost * (1 + cost_tol), (ec, oracle.expected_cost)
    gains, ref = -ctl.F[-6:-1, 0, 0], -oracle.controller.F[-6:-1, 0, 0]
    np.testing.assert_allclose(gains, ref, rtol=0.2)  # the late gains the success test hinges on
    rate = success(sample_rollouts(PointMass(task), ctl, [0], n, seed=21)).mean()
    assert rate >= success_min, rate
    # the last step is optimised too: it only pays Qu, so its gain goes to 0
    assert np.abs(ctl.F[-1]).max() < 0.05


def test_exact_model_from_the_noise_blind_lqr(task, oracle):
    model = exact_model(task, 0)  # P_1 = diag(0.1, 0.1, 0, 0): singular, as the task's own
    lqr = noise_blind_lqr(task, 0).controller
    new, hist = EMTrajectoryOptimizer(task.make_cost()).fit(model, lqr, iterations=5)
    _check_against_oracle(task, oracle, new, 0.005, 0.65)
    # the paper's iteration, at its cost_weight and with its noise-blind closed loop, stays at the LQR
    # (two iterations: each raises 𝓛 by about 1e-6 with IPOPT stopping at Error_In_Step_Computation after
    # 120-170 iterations, 10 s each, so five show the same as two)
    paper, _ = EMTrajectoryOptimizer(task.make_cost(), EMSettings.paper()).fit(model, lqr, iterations=2)
    assert expected_cost(task, paper, 0) > oracle.expected_cost * 1.05
    assert success(sample_rollouts(PointMass(task), paper, [0], 200, seed=21)).mean() < 0.05


@pytest.mark.slow
def test_exact_model_from_the_drift_controller(task, oracle):
    model = exact_model(task, 0)
    # 25 iterations: from this weak start the path to the optimum depends on rounding (the trust
    # region's accept/reject decisions), so iteration 15 was measured anywhere from +0.05 % to +4.8 %
    # above the optimum's cost after changes of summation order alone; by iteration 25 both paths
    # measured were at +0.014 %
    new, hist = EMTrajectoryOptimizer(task.make_cost()).fit(model, drift_controller(task, 0.5), iterations=25)
    _check_against_oracle(task, oracle, new, 0.01, 0.60)
    assert np.all(np.diff(hist.column("trace_sum")) <= 1e-12)  # Σ shrinks to the floor, never grows
    assert hist[-1].trace_sum == pytest.approx(task.horizon * 2 * 0.01**2)  # every U_k at chol_floor·I
