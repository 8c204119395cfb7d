"""The Reacher's yardsticks (SPEC §12): the noise-aware optimum on a time-varying linear model,
noise-aware iLQG / noise-blind iLQR on the simulator, their Monte Carlo, and the success test."""

import numpy as np
import pytest

from emgps_casadi.controllers import LinearGaussianController
from emgps_casadi.costs import QuadraticCost
from emgps_casadi.envs.reacher import ReacherCondition, fingertip, reacher_geometry, reacher_success
from emgps_casadi.evaluation.reacher_yardsticks import (
    ReacherPlant,
    evaluate,
    inverse_kinematics,
    pd_policy,
)
from emgps_casadi.errors import UsageError
from emgps_casadi.trajopt.ilqg import ilqg
from emgps_casadi.trajopt.lqr import finite_horizon_lqr
from emgps_casadi.trajopt.noise_aware_lq import (
    LQProblem,
    expected_cost,
    gradient,
    lqr_controller,
    moments,
    noise_aware_lq,
    noise_blind_lq,
)


def random_problem(seed=0, K=12, nx=4, nu=2, cross=True, **kw):
    """A time-varying, stable-ish linear model with a PSD cost in y = [x; u] and a final term."""
    rng = np.random.default_rng(seed)
    A = np.eye(nx) + 0.15 * rng.standard_normal((K, nx, nx))
    B = 0.4 * rng.standard_normal((K, nx, nu))
    c = 0.1 * rng.standard_normal((K, nx))
    n = nx + nu
    R = rng.standard_normal((K, n, n)) * (0.3 if cross else 0.0)
    C = R @ np.swapaxes(R, 1, 2) + np.diag(np.r_[np.ones(nx), 0.2 * np.ones(nu)])[None]
    q = rng.standard_normal((K, n))
    G = rng.standard_normal((nx, nx))
    args = dict(A=A, B=B, c=c, cost_C=C, cost_c=q, final_C=G @ G.T + np.eye(nx), final_c=rng.standard_normal(nx),
                m0=rng.standard_normal(nx))
    args.update(kw)
    return LQProblem(**args)


def riccati_augmented(pr: LQProblem):
    """An independent LQR: Riccati on z = [x; 1] with the cost ½ [z; u]ᵀ M [z; u], no noise terms."""
    K, nx, nu = pr.K, pr.nx, pr.nu
    V = np.zeros((nx + 1, nx + 1))
    V[:nx, :nx] = pr.final_C
    V[:nx, nx] = V[nx, :nx] = pr.final_c
    gains = []
    for k in reversed(range(K)):
        # z' = T [z; u] with T = [[A, c, B], [0, 1, 0]]
        T = np.zeros((nx + 1, nx + 1 + nu))
        T[:nx, :nx], T[:nx, nx], T[:nx, nx + 1:], T[nx, nx] = pr.A[k], pr.c[k], pr.B[k], 1.0
        M = np.zeros((nx + 1 + nu, nx + 1 + nu))
        idx = np.r_[np.arange(nx), nx + 1 + np.arange(nu)]
        M[np.ix_(idx, idx)] = pr.cost_C[k]
        M[idx, nx] = M[nx, idx] = pr.cost_c[k]
        Q = M + T.T @ V @ T
        Quu, Quz = Q[nx + 1:, nx + 1:], Q[nx + 1:, :nx + 1]
        L = -np.linalg.solve(Quu, Quz)
        gains.append(L)
        V = Q[:nx + 1, :nx + 1] + Quz.T @ L
    gains = gains[::-1]
    return np.array([g[:, :nx] for g in gains]), np.array([g[:, nx] for g in gains])


# -- the noise-aware optimum on a linear model -------------------------------------------------
def test_noise_blind_equals_finite_horizon_lqr():
    rng = np.random.default_rng(3)
    K, nx, nu = 10, 4, 2
    A = np.eye(nx) + 0.1 * rng.standard_normal((K, nx, nx))
    B = 0.5 * rng.standard_normal((K, nx, nu))
    c = 0.1 * rng.standard_normal((K, nx))
    cost = QuadraticCost(np.diag([1.0, 2.0, 0.1, 0.1]), 0.3 * np.eye(nu), np.array([1.0, -1.0, 0.0, 0.0]),
                         np.array([0.1, 0.0]))
    C = np.zeros((K, nx + nu, nx + nu))
    C[:, :nx, :nx], C[:, nx:, nx:] = 2 * cost.Qx, 2 * cost.Qu  # Y = (x − x*)ᵀQx(x − x*) + …
    q = np.broadcast_to(np.r_[-2 * cost.Qx @ cost.x_target, -2 * cost.Qu @ cost.u_target], (K, nx + nu))
    # P0 and W positive definite: every gain is identifiable, so IPOPT's must be LQR's too
    pr = LQProblem(A=A, B=B, c=c, cost_C=C, cost_c=q, m0=np.zeros(nx), P0=0.1 * np.eye(nx),
                   process_cov=0.01 * np.eye(nx))
    ref = finite_horizon_lqr(A, B, c, cost, K)
    for method in ("newton", "sweeps", "ipopt"):
        ctl = noise_aware_lq(pr, method=method).controller
        np.testing.assert_allclose(ctl.F, ref.F, atol=1e-7, err_msg=method)
        np.testing.assert_allclose(ctl.e, ref.e, atol=1e-7, err_msg=method)
    np.testing.assert_allclose(lqr_controller(pr).F, ref.F, atol=1e-12)


def test_lqr_with_cross_terms_and_final_cost_matches_an_independent_riccati():
    pr = random_problem(1, K=15)
    F_ref, e_ref = riccati_augmented(pr)
    for ctl in (lqr_controller(pr), noise_aware_lq(pr, method="sweeps").controller):
        np.testing.assert_allclose(ctl.F, F_ref, atol=1e-9)
        np.testing.assert_allclose(ctl.e, e_ref, atol=1e-9)


def test_predicted_cost_equals_monte_carlo_on_the_linear_model():
    pr = random_problem(2, K=12, noise=[0.05, 0.02, 0.1, 0.0], P0=0.05 * np.eye(4), process_cov=0.01 * np.eye(4),
                        action_cov=0.01)
    sol = noise_aware_lq(pr)
    ctl = sol.controller
    rng = np.random.default_rng(0)
    N = 40_000
    x = pr.m0 + rng.standard_normal((N, 4)) @ np.linalg.cholesky(pr.P0).T
    J = np.zeros(N)
    for k in range(pr.K):
        u = ctl.mean(k, x + rng.standard_normal((N, 4)) * np.sqrt(pr.noise)) + rng.standard_normal((N, 2)) @ ctl.chol[k]
        y = np.hstack([x, u])
        J += 0.5 * np.einsum("ni,ij,nj->n", y, pr.cost_C[k], y) + y @ pr.cost_c[k]
        x = x @ pr.A[k].T + u @ pr.B[k].T + pr.c[k] + rng.standard_normal((N, 4)) * 0.1
    J += 0.5 * np.einsum("ni,ij,nj->n", x, pr.final_C, x) + x @ pr.final_c
    se = J.std() / np.sqrt(N)
    assert abs(J.mean() - sol.expected_cost) < 4 * se, (J.mean(), sol.expected_cost, se)
    assert sol.expected_cost == pytest.approx(expected_cost(pr, ctl), abs=1e-12)


def test_noise_aware_beats_noise_blind_and_the_methods_agree():
    pr = random_problem(4, K=8, noise=0.05)
    aware = noise_aware_lq(pr)
    blind = noise_blind_lq(pr)
    assert aware.expected_cost < blind.expected_cost - 1e-3
    assert blind.info["planned_cost"] < blind.expected_cost  # the noise costs what it ignores
    gF, ge = gradient(pr, aware.controller.F, aware.controller.e)
    assert np.abs(gF).max() < 1e-7 and np.abs(ge).max() < 1e-9
    # the gradient is the one of the closed form
    F, e = np.array(aware.controller.F) * 0.8, np.array(aware.controller.e)
    gF, ge = gradient(pr, F, e)
    rng = np.random.default_rng(0)
    dF, de = rng.standard_normal(F.shape), rng.standard_normal(e.shape)
    h = 1e-6  # J is a polynomial of degree 2K in F: larger steps see its third derivative
    fd = (moments(pr, F + h * dF, e + h * de).total - moments(pr, F - h * dF, e - h * de).total) / (2 * h)
    assert fd == pytest.approx(np.sum(gF * dF) + np.sum(ge * de), rel=1e-4)
    for method in ("sweeps", "ipopt"):
        other = noise_aware_lq(pr, method=method)
        assert other.expected_cost == pytest.approx(aware.expected_cost, rel=1e-9), method
        np.testing.assert_allclose(other.controller.F, aware.controller.F, atol=1e-5, err_msg=method)
    sweeps = noise_aware_lq(pr, method="sweeps").info["history"]
    assert np.all(np.diff(sweeps) <= 1e-12)  # exact block steps never raise J


def test_box_rows_have_no_feedback_and_stay_in_the_box():
    pr = random_problem(5, K=10, noise=0.05)
    clamped = np.zeros((10, 2), bool)
    clamped[1:4, 0] = clamped[6, 1] = True
    pb = pr.replace(clamped=clamped, lower=-0.2, upper=0.2)
    sol = noise_aware_lq(pb)
    F, e = np.asarray(sol.controller.F), np.asarray(sol.controller.e)
    assert np.all(F[clamped] == 0.0) and np.all(np.abs(e[clamped]) <= 0.2 + 1e-12)
    assert np.any(np.isclose(np.abs(e[clamped]), 0.2))  # a bound is active
    gF, ge = gradient(pb, F, e)
    assert np.abs(gF[~clamped]).max() < 1e-7 and np.abs(ge[~clamped]).max() < 1e-9
    # KKT: at a lower bound J must rise inwards, at an upper one too
    at_lo, at_hi = clamped & np.isclose(e, -0.2), clamped & np.isclose(e, 0.2)
    assert np.all(ge[at_lo] >= -1e-9) and np.all(ge[at_hi] <= 1e-9)
    ip = noise_aware_lq(pb, method="ipopt")
    assert ip.expected_cost == pytest.approx(sol.expected_cost, rel=1e-9)


def test_bad_input_is_refused_with_its_name():
    pr = random_problem(0, K=5)
    args = dict(A=pr.A, B=pr.B, c=pr.c, cost_C=pr.cost_C, cost_c=pr.cost_c, m0=pr.m0)
    with pytest.raises(UsageError, match="B must have shape"):
        LQProblem(**{**args, "B": pr.B[:, :3]})
    with pytest.raises(UsageError, match="cost_C must have shape"):
        LQProblem(**{**args, "cost_C": pr.cost_C[:4]})
    with pytest.raises(UsageError, match="^c: must be finite"):
        LQProblem(**{**args, "c": np.where(pr.c > 0, np.nan, pr.c)})
    with pytest.raises(UsageError, match="cost_C must be symmetric"):
        LQProblem(**{**args, "cost_C": pr.cost_C + np.triu(np.ones((6, 6)), 1)})
    with pytest.raises(UsageError, match="noise: the measurement variances must be non-negative"):
        LQProblem(**args, noise=-0.1)
    with pytest.raises(UsageError, match=r"action_cov\[0\] must be positive definite"):
        LQProblem(**args, action_cov=0.0)
    with pytest.raises(UsageError, match="P0 must be positive semidefinite"):
        LQProblem(**args, P0=-np.eye(4))
    with pytest.raises(UsageError, match="clamped must be booleans"):
        LQProblem(**args, clamped=np.zeros((5, 2)))
    bad = pr.cost_C.copy()
    bad[2, 4, 4] = bad[2, 5, 5] = -5.0
    with pytest.raises(UsageError, match=r"cost_C\[2\] must be positive semidefinite"):
        noise_aware_lq(LQProblem(**{**args, "cost_C": bad}))
    with pytest.raises(UsageError, match="method"):
        noise_aware_lq(pr, method="bfgs")
    with pytest.raises(UsageError, match="start must be"):
        noise_aware_lq(pr, start=LinearGaussianController.constant(4, 4, 2))


# -- the success test -------------------------------------------------------------------------
def holding(target, K=6, offset=0.0, u_tested=(0.0, 0.0), u_last=(0.0, 0.0), last_state_offset=0.0):
    """A hand-built rollout: the arm still at an IK solution of ``target`` (the fingertip shifted by
    ``offset`` metres along the forearm at the tested state), chosen torques."""
    g = reacher_geometry()
    q = inverse_kinematics(target, g)[0]
    X = np.tile(np.r_[q, 0.0, 0.0], (K + 1, 1))
    # moving the shoulder by δ moves the fingertip by |p − base| δ: shift the tested state by offset
    r = np.linalg.norm(np.asarray(target) - np.asarray(g.base))
    X[K - 1, 0] += offset / r
    X[K, 0] += last_state_offset / r
    U = np.zeros((K, 2))
    U[K - 2], U[K - 1] = u_tested, u_last
    return X, U


def test_success_on_hand_built_cases():
    t = np.array([-0.1, 0.12])
    X, U = holding(t)
    assert np.linalg.norm(fingertip(X[-2]) - t) < 1e-12
    assert reacher_success(X, U, t) is True
    assert reacher_success(*holding(t, offset=0.0195), t) is True
    assert reacher_success(*holding(t, offset=0.0205), t) is False  # a chord of 0.0205 m: ~0.0205 away
    assert reacher_success(*holding(t, u_tested=(0.14, 0.14)), t) is True  # ‖u‖ = 0.198
    assert reacher_success(*holding(t, u_tested=(0.15, 0.15)), t) is False  # ‖u‖ = 0.212
    # the last action and the last state are not tested
    assert reacher_success(*holding(t, u_last=(1.0, -1.0), last_state_offset=0.1), t) is True
    # batches, and radii of one's own
    Xs = np.stack([holding(t)[0], holding(t, offset=0.03)[0]])
    Us = np.stack([holding(t)[1], holding(t)[1]])
    np.testing.assert_array_equal(reacher_success(Xs, Us, t), [True, False])
    np.testing.assert_array_equal(reacher_success(Xs, Us, t, radius=0.05), [True, True])


def test_success_refuses_bad_input():
    X, U = holding([0.1, 0.1])
    with pytest.raises(UsageError, match="actions must have shape"):
        reacher_success(X, U[:-1], [0.1, 0.1])
    with pytest.raises(UsageError, match="states must have shape"):
        reacher_success(X[:, :3], U, [0.1, 0.1])
    with pytest.raises(UsageError, match="K ≥ 2"):
        reacher_success(X[:2], U[:1], [0.1, 0.1])
    X[-2, 0] = np.nan
    with pytest.raises(UsageError, match="NaN"):
        reacher_success(X, U, [0.1, 0.1])
    with pytest.raises(UsageError, match="radius"):
        reacher_success(*holding([0.1, 0.1]), [0.1, 0.1], radius=0.0)


def test_inverse_kinematics_gives_both_elbows():
    g = reacher_geometry()
    for t in ([-0.15, 0.05], [0.12, 0.12], [0.05, -0.15]):
        qs = inverse_kinematics(t, g, q1_near=0.0)
        assert len(qs) == 2 and qs[0][1] * qs[1][1] < 0
        for q in qs:
            np.testing.assert_allclose(fingertip(q, g), t, atol=1e-12)
            assert abs(q[0]) <= np.pi


# -- the iterative yardsticks on the Reacher ---------------------------------------------------
@pytest.fixture(scope="module")
def behind():
    """iLQG and iLQR from the better PD start on a target behind the start (ϖ = 1e-2, SPEC §12)."""
    cond = ReacherCondition(q0=[0.0, 0.0], target=[-0.15, 0.05])
    system = ReacherPlant(cond)
    q = inverse_kinematics(cond.target, system.derivatives.geometry)[0]
    aware = ilqg(system, pd_policy(q), 1e-2)
    blind = ilqg(system, pd_policy(q), 1e-2, plan_noise=0.0)
    return cond, system, aware, blind


def test_ilqg_lowers_the_cost_monotonically_and_predicts_monte_carlo(behind):
    cond, system, aware, blind = behind
    h = np.array(aware.info["history"])
    assert aware.info["converged"] and aware.info["iterations"] >= 2
    assert np.all(np.diff(h) < 0) and h[-1] < 0.95 * h[0]
    # the controller's noise-free mean is the final nominal
    X, U = system.rollout(lambda k, x: aware.controller.mean(k, x))
    np.testing.assert_allclose(X, aware.states, atol=1e-12)
    ev = evaluate(aware.controller, cond, 1e-2, n_rollouts=40, seed=1).summary()
    # stated: within 0.1 % (clipping at the clamped bounds and third-order terms; the s.e. is ~2e-5)
    assert ev["mean_cost"] == pytest.approx(aware.expected_cost, rel=1e-3)
    assert ev["success_rate"] == 1.0 and ev["limit_steps_per_rollout"] == 0.0


def test_noise_blind_ilqr_costs_more_and_fails_the_success_test(behind):
    cond, system, aware, blind = behind
    assert blind.planned_cost < blind.expected_cost  # it planned without the noise
    assert aware.expected_cost < blind.expected_cost
    ev = evaluate(blind.controller, cond, 1e-2, n_rollouts=40, seed=1).summary()
    assert ev["success_rate"] < 0.5
    assert ev["mean_cost"] == pytest.approx(blind.expected_cost, rel=1e-2)


def test_ilqg_refuses_bad_input(behind):
    _, system, _, _ = behind
    with pytest.raises(UsageError, match=r"start: must have shape \(50, 2\)"):
        ilqg(system, np.zeros((3, 2)), 1e-2)
    with pytest.raises(UsageError, match="noise"):
        ilqg(system, np.zeros((50, 2)), -1.0)
    with pytest.raises(UsageError, match="system: missing"):
        ilqg(object(), np.zeros((50, 2)), 1e-2)
    with pytest.raises(UsageError, match="controller must be"):
        evaluate(LinearGaussianController.constant(50, 3, 2), ReacherCondition(q0=[0, 0], target=[0.1, 0.1]), 0.0)
