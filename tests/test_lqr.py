"""Finite-horizon LQR against python-control's dlqr and a dense quadratic program."""

import control
import numpy as np
import pytest

from emgps_casadi.config import Task
from emgps_casadi.costs import QuadraticCost
from emgps_casadi.envs import PointMass, exact_linear_dynamics
from emgps_casadi.trajopt import finite_horizon_lqr


def test_long_horizon_gain_equals_dlqr():
    rng = np.random.default_rng(0)
    A = np.eye(3) + 0.1 * rng.normal(size=(3, 3))
    B = rng.normal(size=(3, 2))
    cost = QuadraticCost(np.diag([1.0, 2.0, 0.5]), np.diag([0.3, 0.1]), np.zeros(3), np.zeros(2))
    ctl = finite_horizon_lqr(A, B, np.zeros(3), cost, K=300)
    K_inf, _, _ = control.dlqr(A, B, cost.Qx, cost.Qu)
    # far from the end the gains are the stationary ones; the last step has no cost-to-go
    np.testing.assert_allclose(ctl.F[0], -K_inf, rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(ctl.F[-1], 0.0, atol=1e-12)


def test_matches_dense_open_loop_optimum():
    """From a known x_1 and deterministic affine dynamics, LQR's actions solve the stacked QP."""
    rng = np.random.default_rng(1)
    K, nx, nu = 6, 3, 2
    A = rng.normal(size=(K, nx, nx)) * 0.5
    B = rng.normal(size=(K, nx, nu))
    c = rng.normal(size=(K, nx))
    cost = QuadraticCost(np.diag([1.0, 0.0, 2.0]), np.diag([0.5, 0.2]), rng.normal(size=nx), rng.normal(size=nu))
    x1 = rng.normal(size=nx)
    # x_k = G_k U + h_k, stacked over k = 1..K
    G = np.zeros((K, nx, K * nu))
    h = np.zeros((K, nx))
    h[0] = x1
    for k in range(K - 1):
        G[k + 1] = A[k] @ G[k]
        G[k + 1][:, k * nu : (k + 1) * nu] += B[k]
        h[k + 1] = A[k] @ h[k] + c[k]
    H = np.kron(np.eye(K), cost.Qu) + sum(G[k].T @ cost.Qx @ G[k] for k in range(K))
    g = np.tile(cost.Qu @ cost.u_target, K) - sum(G[k].T @ cost.Qx @ (h[k] - cost.x_target) for k in range(K))
    U_qp = np.linalg.solve(H, g)
    ctl = finite_horizon_lqr(A, B, c, cost, K)
    x, U = x1, []
    for k in range(K):
        u = ctl.F[k] @ x + ctl.e[k]
        U.append(u)
        x = A[k] @ x + B[k] @ u + c[k]
    np.testing.assert_allclose(np.concatenate(U), U_qp, rtol=1e-9, atol=1e-9)


def test_point_mass_reaches_target_without_noise():
    env = PointMass(noise=0.0)
    A, B, c = exact_linear_dynamics(env.task)
    ctl = finite_horizon_lqr(A, B, c, env.cost, env.horizon)
    _, info = env.reset(seed=0)
    for k in range(env.horizon):
        _, _, _, _, info = env.step(ctl.mean(k, info["state"]))
    assert np.linalg.norm(info["state"][:2] - [5.0, 20.0]) < 0.05


def test_the_oracle_hessian_equals_casadis_hessian_of_the_expected_cost():
    """The moment recursion's second-order adjoint (IPOPT's hess_lag for the oracle) against casadi's own Hessian."""
    import casadi as ca

    from emgps_casadi.evaluation import yardsticks as reference

    task = Task(horizon=6)
    nlp = reference._oracle_nlp(6, 4, 2)
    ctl = reference.noise_blind_lqr(task, 1).controller
    rng = np.random.default_rng(0)
    ctl = ctl.with_params(F=ctl.F + 0.3 * rng.standard_normal(ctl.F.shape), e=ctl.e + rng.standard_normal(ctl.e.shape))
    p = reference._parameters(task, 1, ctl.cov, reference.measurement_variances(task))
    x = nlp.pack(ctl)
    J, g, H = nlp.hessian(x, p)
    xs, ps = ca.MX.sym("x", x.size), ca.MX.sym("p", p.size)
    Hr, gr = ca.hessian(nlp.cost(xs, ps), xs)
    ref = ca.Function("ref", [xs, ps], [nlp.cost(xs, ps), gr, Hr])
    Jr, gr, Hr = (np.asarray(v, float) for v in ref(x, p))
    assert J == pytest.approx(float(Jr.ravel()[0]), rel=1e-12)
    np.testing.assert_allclose(g, gr.ravel(), atol=1e-9 * np.abs(gr).max())
    np.testing.assert_allclose(H, Hr, atol=1e-9 * np.abs(Hr).max())
    # IPOPT's callback hands over the upper triangle of λ_f ∇²J
    up = np.asarray(ca.densify(nlp._hess_lag(x, p, 2.0, ca.DM(0, 1))))
    np.testing.assert_allclose(up, np.triu(2.0 * H), atol=1e-9 * np.abs(Hr).max())
