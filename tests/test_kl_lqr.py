"""KL-constrained LQR (SPEC §8): the unconstrained limit, the bound, and a dual search that terminates."""

import numpy as np
import pytest

from emgps_casadi.config import Task
from emgps_casadi.controllers import LinearGaussianController
from emgps_casadi.costs import QuadraticCost
from emgps_casadi.envs import exact_linear_dynamics
from emgps_casadi.trajopt import finite_horizon_lqr
from emgps_casadi.trajopt.kl_lqr import ETA_MIN, kl_divergence, kl_lqr, quadratic_cost_terms


def point_mass(K=30):
    task = Task()
    A, B, c = exact_linear_dynamics(task)
    W = 1e-4 * np.eye(4)
    return task, np.broadcast_to(A, (K, 4, 4)), B, c, W, task.make_cost()


def random_system(rng, K=8, nx=3, nu=2):
    A = np.eye(nx) + 0.2 * rng.standard_normal((K, nx, nx))
    B = rng.standard_normal((K, nx, nu))
    c = rng.standard_normal((K, nx))
    W = np.stack([0.1 * np.eye(nx)] * K)
    cost = QuadraticCost(np.diag(rng.uniform(0.5, 2.0, nx)), 0.3 * np.eye(nu), rng.standard_normal(nx), np.zeros(nu))
    return A, B, c, W, cost


def test_quadratic_cost_terms_reproduce_the_cost():
    rng = np.random.default_rng(0)
    *_, cost = random_system(rng)
    C, cv = quadratic_cost_terms(cost)
    ys = rng.standard_normal((5, 5))
    vals = [0.5 * y @ C @ y + cv @ y - cost.value(y[:3], y[3:]) for y in ys]
    np.testing.assert_allclose(vals, vals[0], atol=1e-10)  # equal up to the constant


@pytest.mark.parametrize("system", ["point mass", "random"])
def test_without_the_bound_it_is_the_lqr(system):
    """No previous controller: the gains are those of an independent Riccati recursion (tested against python-control)."""
    if system == "point mass":
        task, A, B, c, W, cost = point_mass()
        m1, P1 = task.initial_moments(0)
    else:
        A, B, c, W, cost = random_system(np.random.default_rng(1))
        m1, P1 = np.zeros(3), np.eye(3)
    res = kl_lqr(A, B, c, W, cost, m1, P1)
    ref = finite_horizon_lqr(A, B if B.ndim == 3 else np.broadcast_to(B, (A.shape[0],) + B.shape),
                             c if c.ndim == 2 else np.broadcast_to(c, (A.shape[0],) + c.shape), cost, A.shape[0])
    assert res.status == "unconstrained"
    np.testing.assert_allclose(res.controller.F, ref.F, rtol=1e-8, atol=1e-8)
    np.testing.assert_allclose(res.controller.e, ref.e, rtol=1e-8, atol=1e-8)


def test_the_kl_of_the_new_controller_meets_the_bound():
    A, B, c, W, cost = random_system(np.random.default_rng(2))
    K = A.shape[0]
    prev = LinearGaussianController.constant(K, 3, 2, variance=1.0)
    m1, P1 = np.zeros(3), 0.5 * np.eye(3)
    for eps in (0.5, 2.0, 8.0):
        res = kl_lqr(A, B, c, W, cost, m1, P1, prev=prev, epsilon=eps)
        assert res.status == "converged", res.status
        assert abs(res.kl - eps) < 0.1 * eps
        # an independent check of the KL: Monte Carlo of log p − log p̄ under the new controller
        rng = np.random.default_rng(3)
        n = 40_000
        x = m1 + rng.standard_normal((n, 3)) @ np.linalg.cholesky(P1).T
        total = np.zeros(n)
        new = res.controller
        for k in range(K):
            u = x @ new.F[k].T + new.e[k] + rng.standard_normal((n, 2)) @ new.chol[k]

            def logpdf(mean, cov):
                d = u - mean
                return -0.5 * (np.einsum("ni,ij,nj->n", d, np.linalg.inv(cov), d) + np.linalg.slogdet(2 * np.pi * cov)[1])

            total += logpdf(x @ new.F[k].T + new.e[k], new.cov[k]) - logpdf(x @ prev.F[k].T + prev.e[k], prev.cov[k])
            x = x @ A[k].T + u @ B[k].T + c[k] + rng.standard_normal((n, 3)) @ np.linalg.cholesky(W[k]).T
        assert total.mean() == pytest.approx(res.kl, rel=0.05, abs=0.05)
    # a larger bound lets the controller move further towards the LQR
    lqr = kl_lqr(A, B, c, W, cost, m1, P1).controller
    far = [np.abs(kl_lqr(A, B, c, W, cost, m1, P1, prev=prev, epsilon=eps).controller.e - lqr.e).max() for eps in (0.5, 8.0)]
    assert far[1] < far[0]


@pytest.mark.parametrize("eta0", [1.0, 1000.0])
def test_a_loose_bound_is_inactive_and_kl_is_zero_for_the_same_controller(eta0):
    # from eta0 = 1000 the geometric step used to creep up on ETA_MIN and end at max-iterations
    A, B, c, W, cost = random_system(np.random.default_rng(4))
    K = A.shape[0]
    m1, P1 = np.zeros(3), np.eye(3)
    lqr = kl_lqr(A, B, c, W, cost, m1, P1).controller
    assert kl_divergence(A, B, c, W, lqr, lqr, m1, P1) == pytest.approx(0.0, abs=1e-9)
    # A bound no controller reaches: the search lowers η to ETA_MIN, where the cost term C/η swamps
    # p̄'s. The mean of the controller is then the LQR's (a mean does not depend on the scale of
    # the cost), and its covariance η·Quu⁻¹ is ETA_MIN times the maximum-entropy LQR's (η = 1).
    prev = LinearGaussianController.constant(K, 3, 2, variance=1.0)
    res = kl_lqr(A, B, c, W, cost, m1, P1, prev=prev, epsilon=1e6, eta0=eta0)
    assert res.status == "inactive", res.status
    assert res.eta == pytest.approx(ETA_MIN, rel=1e-12)
    ref = finite_horizon_lqr(A, B, c, cost, K)
    np.testing.assert_allclose(res.controller.F, ref.F, rtol=1e-7, atol=1e-7)
    np.testing.assert_allclose(res.controller.e, ref.e, rtol=1e-7, atol=1e-7)
    np.testing.assert_allclose(res.controller.F, lqr.F, rtol=1e-7, atol=1e-7)
    np.testing.assert_allclose(res.controller.e, lqr.e, rtol=1e-7, atol=1e-7)
    np.testing.assert_allclose(res.controller.cov, ETA_MIN * lqr.cov, rtol=1e-6)


def test_the_dual_search_terminates_when_quu_is_not_positive_definite():
    A, B, c, W, _ = random_system(np.random.default_rng(5))
    K = A.shape[0]
    m1, P1 = np.zeros(3), np.eye(3)
    C = np.zeros((5, 5))
    C[:3, :3], C[3:, 3:] = 2 * np.eye(3), -0.4 * np.eye(2)  # an expansion that rewards large actions
    concave = (C, np.zeros(5))
    with pytest.raises(ValueError, match="not convex in the action"):
        kl_lqr(A, B, c, W, concave, m1, P1)
    prev = LinearGaussianController.constant(K, 3, 2, variance=0.5)
    res = kl_lqr(A, B, c, W, concave, m1, P1, prev=prev, epsilon=1.0)
    assert res.status in ("converged", "max-iterations") and res.iterations <= 50
    assert np.all(np.linalg.eigvalsh(res.controller.cov) > 0)
    # a previous controller too broad to regularise it: the search gives up, says so, and keeps p̄
    broad = LinearGaussianController.constant(K, 3, 2, variance=1e30)
    res = kl_lqr(A, B, c, W, concave, m1, P1, prev=broad, epsilon=1.0)
    assert res.status == "no-pd-solution" and res.controller is broad


def test_step_multiplier_hand_computed():
    from emgps_casadi.trajopt.kl_lqr import step_multiplier

    assert step_multiplier(1.0, 0.5, 1.0) == pytest.approx(1.0)  # half the predicted gain: 1/(2·0.5)
    assert step_multiplier(1.0, 0.9, 1.0) == pytest.approx(5.0)  # better than expected: capped at ×5
    assert step_multiplier(1.0, -1.0, 1.0) == pytest.approx(0.25)  # worse: 1/(2·2)
    assert step_multiplier(1.0, 1.0, 4.0, high=10.0) == pytest.approx(10.0)  # pred = act: ×5, capped at high
    assert step_multiplier(1.0, -100.0, 0.5, low=0.1) == pytest.approx(0.1)
    from emgps_casadi import NumericalError

    with pytest.raises(NumericalError, match="step_multiplier: the predicted and actual improvements must be finite"):
        step_multiplier(np.nan, 0.0, 1.0)  # computed improvements, not the user's input


def test_per_step_kl_meets_each_bound_and_sums_to_the_total():
    from emgps_casadi.trajopt.kl_lqr import kl_lqr_per_step, kl_per_step

    A, B, c, W, cost = random_system(np.random.default_rng(6))
    K = A.shape[0]
    prev = LinearGaussianController.constant(K, 3, 2, variance=1.0)
    m1, P1 = np.zeros(3), 0.5 * np.eye(3)
    eps = np.linspace(0.05, 0.4, K)
    res = kl_lqr_per_step(A, B, c, W, cost, m1, P1, prev, eps)
    assert res.status == "converged", (res.status, res.kl, eps)
    assert np.all(np.abs(res.kl - eps) < 0.1 * eps)
    # the per-step KLs are the terms of the horizon's KL (checked against Monte Carlo above)
    assert res.kl.sum() == pytest.approx(kl_divergence(A, B, c, W, res.controller, prev, m1, P1), rel=1e-10)
    np.testing.assert_allclose(kl_per_step(A, B, c, W, res.controller, prev, m1, P1), res.kl)


def test_per_step_with_loose_bounds_is_the_lqr():
    from emgps_casadi.trajopt.kl_lqr import kl_lqr_per_step

    A, B, c, W, cost = random_system(np.random.default_rng(7))
    K = A.shape[0]
    prev = LinearGaussianController.constant(K, 3, 2, variance=1.0)
    res = kl_lqr_per_step(A, B, c, W, cost, np.zeros(3), np.eye(3), prev, 1e9, eta0=1e-8)
    lqr = finite_horizon_lqr(A, B, c, cost, K)
    assert res.status == "converged"
    np.testing.assert_allclose(res.controller.F, lqr.F, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(res.controller.e, lqr.e, rtol=1e-5, atol=1e-5)


def concave_step_system(seed=0, K=10, concavity=10.0):
    """A random system whose cost rewards large actions at one step (step 4): its Quu is PD only for large η_4."""
    A, B, c, W, cost = random_system(np.random.default_rng(seed), K=K)
    C, cv = quadratic_cost_terms(cost)
    C, cv = np.repeat(C[None], K, 0), np.repeat(cv[None], K, 0)
    C[4, 3:, 3:] -= concavity * np.eye(2)
    return A, B, c, W, (C, cv), LinearGaussianController.constant(K, 3, 2, variance=1.0)


def test_one_concave_step_raises_only_its_own_eta_and_every_step_meets_its_bound():
    from emgps_casadi.trajopt.kl_lqr import kl_lqr_per_step

    # before: a non-PD step raised η and the lower bracket of every step, and the search ended
    # at max-iterations with KL/ε = 0.03 at some steps
    A, B, c, W, cost, prev = concave_step_system()
    eps = np.full(A.shape[0], 0.1)
    res = kl_lqr_per_step(A, B, c, W, cost, np.zeros(3), 0.5 * np.eye(3), prev, eps)
    assert res.status == "converged", (res.status, res.kl / eps)
    assert np.all(np.abs(res.kl / eps - 1) < 0.1), res.kl / eps
    # the KL is measured independently by the rewrite of GPS's formulas
    from gps_reference import _kl

    np.testing.assert_allclose(_kl(A, B, c, W, res.controller.F, res.controller.e, res.controller.cov, prev.F,
                                   prev.e, prev.cov, np.zeros(3), 0.5 * np.eye(3)), res.kl, rtol=1e-8)


def test_over_many_concave_systems_it_converges_where_gps_search_does_not():
    from gps_reference import gps_per_step_search
    from emgps_casadi.trajopt.kl_lqr import kl_lqr_per_step

    ours = theirs = 0
    for seed in range(4):
        for concavity in (2.0, 10.0):
            A, B, c, W, cost, prev = concave_step_system(seed, concavity=concavity)
            eps = np.full(A.shape[0], 0.1)
            res = kl_lqr_per_step(A, B, c, W, cost, np.zeros(3), 0.5 * np.eye(3), prev, eps)
            ours += res.status == "converged" and bool(np.all(np.abs(res.kl / eps - 1) < 0.1))
            theirs += gps_per_step_search(A, B, c, W, *cost, np.zeros(3), 0.5 * np.eye(3), prev, eps).converged
    assert ours == 8 and theirs <= 4, (ours, theirs)


def test_a_stale_bracket_is_reopened_on_the_point_mass_from_gps_init_pd():
    from emgps_casadi.trajopt.kl_lqr import kl_lqr_per_step

    # before: step 28's bracket locked at η = 1 while its KL was 83× its bound
    task, A, B, c, _, cost = point_mass()
    K = A.shape[0]
    m1, P1 = task.initial_moments(0)
    prev = LinearGaussianController.constant(K, 4, 2, variance=5.0)  # GPS's init_pd: zero mean, variance 5
    eps = np.full(K, 2.0 / K)
    res = kl_lqr_per_step(A, B, c, 1e-6 * np.eye(4), cost, m1, P1, prev, eps)
    assert res.status == "converged"
    assert np.all(np.abs(res.kl / eps - 1) < 0.1), res.kl / eps


@pytest.mark.parametrize("seed", [3, 4, 6])
def test_per_step_search_takes_gps_route_where_no_bracket_goes_stale(seed):
    """Same η per step as the rewrite of GPS's search (with the same frozen-step rule), to 1e-6."""
    from gps_reference import gps_per_step_search
    from emgps_casadi.trajopt.kl_lqr import kl_lqr_per_step

    A, B, c, W, cost = random_system(np.random.default_rng(seed), K=10)
    K = A.shape[0]
    C, cv = quadratic_cost_terms(cost)
    prev = LinearGaussianController.constant(K, 3, 2, variance=1.0)
    eps = np.linspace(0.05, 0.4, K)
    res = kl_lqr_per_step(A, B, c, W, cost, np.zeros(3), 0.5 * np.eye(3), prev, eps)
    gps = gps_per_step_search(A, B, c, W, np.repeat(C[None], K, 0), np.repeat(cv[None], K, 0),
                              np.zeros(3), 0.5 * np.eye(3), prev, eps, freeze_converged=True)
    assert gps.converged and res.status == "converged" and res.iterations == gps.rounds
    np.testing.assert_allclose(res.eta, gps.eta, rtol=1e-6)
    np.testing.assert_allclose(res.controller.F, gps.F, rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(res.kl, gps.kl, rtol=1e-6)


def test_run_to_a_tight_tolerance_each_step_solves_its_own_kl_equation():
    from emgps_casadi.trajopt.kl_lqr import kl_lqr_per_step

    A, B, c, W, cost = random_system(np.random.default_rng(1), K=10)
    K = A.shape[0]
    prev = LinearGaussianController.constant(K, 3, 2, variance=1.0)
    eps = np.linspace(0.05, 0.4, K)
    res = kl_lqr_per_step(A, B, c, W, cost, np.zeros(3), 0.5 * np.eye(3), prev, eps, tol=1e-9)
    assert res.status == "converged"
    np.testing.assert_allclose(res.kl, eps, rtol=1e-9)


def test_the_total_kl_retry_after_a_non_pd_quu_adds_a_doubling_increment_to_the_start(monkeypatch):
    """GPS's total-KL branch retries at η0 + δ, η0 + 2δ, η0 + 4δ, … (not cumulatively)."""
    import importlib

    module = importlib.import_module("emgps_casadi.trajopt.kl_lqr")  # the package re-exports a function of that name
    A, B, c, W, cost = random_system(np.random.default_rng(5))
    K = A.shape[0]
    tried = []
    real = module.backward_pass

    def failing_three_times(*args):
        tried.append(args[-1])
        return None if len(tried) <= 3 else real(*args)

    monkeypatch.setattr(module, "backward_pass", failing_three_times)
    prev = LinearGaussianController.constant(K, 3, 2, variance=1.0)
    kl_lqr(A, B, c, W, cost, np.zeros(3), np.eye(3), prev=prev, epsilon=1.0, eta0=2.0, max_iterations=1)
    np.testing.assert_allclose(tried, [2.0, 2.0 + 1e-4, 2.0 + 2e-4, 2.0 + 4e-4])
