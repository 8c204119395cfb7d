"""Costs that are not quadratic (SPEC §12): CasADi costs, their local expansion, and what EM makes of them.

Against finite differences, dense algebra and Monte Carlo; and the point mass's quadratic cost
written as a CasADi least-squares cost gives EM the same controllers as the quadratic cost itself.
"""

import casadi as ca
import numpy as np
import pytest

from emgps_casadi import UsageError
from emgps_casadi.casadi_cost import CasadiCost
from emgps_casadi.controllers import LinearGaussianController
from emgps_casadi.costs import QuadraticCost, QuadraticExpansion, expand_along, fold_final
from emgps_casadi.em import EMSettings, EMTrajectoryOptimizer, predicted_cost_to_go
from emgps_casadi.em.observations import pseudo_observations
from finite_differences import numerical_gradient_hessian
from random_problems import rand_model

NX, NU, K = 3, 2, 4


def nonlinear_cost(least_squares=True, hessian=None, final=True):
    """ℓ = ‖[sin(x0 + p0) − x1 x2; x0² − p1; 0.3 u0 u1 + u0]‖², ℓ_K = ‖[cos x0 − p0; x1 x2]‖²."""
    x, u, p = ca.SX.sym("x", NX), ca.SX.sym("u", NU), ca.SX.sym("p", 2)
    r = ca.vertcat(ca.sin(x[0] + p[0]) - x[1] * x[2], x[0] ** 2 - p[1], 0.3 * u[0] * u[1] + u[0])
    rK = ca.vertcat(ca.cos(x[0]) - p[0], x[1] * x[2])
    if least_squares:
        run, fin = ca.Function("r", [x, u, p], [r]), ca.Function("rK", [x, p], [rK])
    else:
        run, fin = ca.Function("l", [x, u, p], [ca.sumsqr(r)]), ca.Function("lK", [x, p], [ca.sumsqr(rK)])
    return CasadiCost(run, fin if final else None, params=[0.4, -0.7], least_squares=least_squares, hessian=hessian)


def step_cost(cost, y):
    """ℓ(x, u) of one step through stage_costs (a final state that costs nothing: no final term)."""
    X = np.vstack([y[:NX], np.zeros(NX)])[None]
    return float(cost.stage_costs(X, y[NX:][None, None])[0, 0])


def test_exact_expansion_matches_finite_differences_and_gauss_newton_keeps_the_gradient():
    rng = np.random.default_rng(0)
    X, U = rng.normal(size=(K + 1, NX)), rng.normal(size=(K, NU))
    exact = nonlinear_cost(hessian="exact", final=False)
    gn = nonlinear_cost(final=False)
    scalar = nonlinear_cost(least_squares=False, final=False)
    for cost in (exact, gn, scalar):
        run, final = cost.expand(X, U)
        assert final is None and run.C.shape == (K, NX + NU, NX + NU)
        for k in range(K):
            y = np.concatenate([X[k], U[k]])
            g, H = numerical_gradient_hessian(lambda v: step_cost(cost, v), y)
            # the expansion's value and gradient at its own point are ℓ's
            assert 0.5 * y @ run.C[k] @ y + run.c[k] @ y + run.const[k] == pytest.approx(step_cost(cost, y), rel=1e-10)
            np.testing.assert_allclose(run.C[k] @ y + run.c[k], g, rtol=1e-6, atol=1e-7)
            if cost is not gn:
                np.testing.assert_allclose(run.C[k], H, rtol=1e-4, atol=1e-5)
    # Gauss–Newton: 2 JᵀJ, PSD, and different from the exact Hessian where the residual does not vanish
    run_gn, _ = gn.expand(X, U)
    run_ex, _ = exact.expand(X, U)
    assert np.linalg.eigvalsh(run_gn.C).min() > -1e-12
    assert np.abs(run_gn.C - run_ex.C).max() > 1e-2


def test_final_term_is_counted_in_the_last_step_and_expanded():
    rng = np.random.default_rng(1)
    cost = nonlinear_cost(hessian="exact")
    X, U = rng.normal(size=(2, K + 1, NX)), rng.normal(size=(2, K, NU))
    no_final = nonlinear_cost(hessian="exact", final=False)
    diff = cost.stage_costs(X, U) - no_final.stage_costs(X, U)
    np.testing.assert_allclose(diff[:, :-1], 0.0, atol=0)
    for n in range(2):
        x = X[n, -1]
        expected = (np.cos(x[0]) - 0.4) ** 2 + (x[1] * x[2]) ** 2
        assert diff[n, -1] == pytest.approx(expected, rel=1e-12)
    _, (Cf, cf, kf) = cost.expand(X[0], U[0])
    x = X[0, -1]
    lK = lambda v: (np.cos(v[0]) - 0.4) ** 2 + (v[1] * v[2]) ** 2  # noqa: E731
    g, H = numerical_gradient_hessian(lK, x)
    np.testing.assert_allclose(Cf @ x + cf, g, rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(Cf, H, rtol=1e-4, atol=1e-5)
    assert 0.5 * x @ Cf @ x + cf @ x + kf == pytest.approx(lK(x), rel=1e-10)


def test_folding_the_final_term_is_its_expectation_over_the_last_transition():
    rng = np.random.default_rng(2)
    A, B, c = rng.normal(size=(NX, NX)), rng.normal(size=(NX, NU)), rng.normal(size=NX)
    W = np.diag([0.1, 0.2, 0.05])
    M = rng.normal(size=(NX, NX))
    Cf, cf, kf = M @ M.T, rng.normal(size=NX), 0.7
    running = QuadraticExpansion(np.zeros((K, NX + NU, NX + NU)), np.zeros((K, NX + NU)), np.zeros(K), NX + NU)
    folded = fold_final(running, (Cf, cf, kf), A, B, c, W)
    y = rng.normal(size=NX + NU)
    w = rng.multivariate_normal(np.zeros(NX), W, size=400_000)
    xn = y[:NX] @ A.T + y[NX:] @ B.T + c + w
    mc = np.mean(0.5 * np.einsum("ni,ij,nj->n", xn, Cf, xn) + xn @ cf + kf)
    value = 0.5 * y @ folded.C[-1] @ y + folded.c[-1] @ y + folded.const[-1]
    assert value == pytest.approx(mc, rel=3e-3)
    np.testing.assert_array_equal(folded.C[:-1], 0.0)


def test_pseudo_observations_carry_any_psd_expansion():
    """‖L y − z‖² differs from ½ yᵀ C y + cᵀ y by a constant (SPEC §6, §12), rank-deficient C included."""
    rng = np.random.default_rng(3)
    n = NX + NU
    J = rng.normal(size=(K, 3, n))  # rank 3 of 5
    r0 = rng.normal(size=(K, 3))
    C = 2 * np.einsum("kri,krj->kij", J, J)
    c = 2 * np.einsum("kri,kr->ki", J, r0)  # in the range of C, as a Gauss–Newton expansion's
    L, z, dropped = pseudo_observations(QuadraticExpansion(C, c, np.zeros(K), n), NX)
    assert L.shape == (K, n, n) and np.abs(dropped).max() < 1e-10
    offsets = []
    for _ in range(5):
        y = rng.normal(size=n) * 3
        res = np.einsum("kri,i->kr", L, y) - z
        offsets.append(np.sum(res**2, axis=1) - (0.5 * np.einsum("i,kij,j->k", y, C, y) + c @ y))
    np.testing.assert_allclose(np.ptp(offsets, axis=0), 0.0, atol=1e-9)
    # a linear term outside the range of C cannot be carried: reported, not hidden
    c_out = c + np.linalg.svd(J[0])[2][-1]  # a null direction of C_1
    _, _, dropped = pseudo_observations(QuadraticExpansion(C, np.vstack([c_out[:1], c[1:]]), np.zeros(K), n), NX)
    assert dropped[0] > 1e-3 and np.abs(dropped[1:]).max() < 1e-10


def quadratic_as_casadi(cost: QuadraticCost) -> CasadiCost:
    """The quadratic cost as a least-squares CasADi cost: r = [Lx (x − x*); Lu (u − u*)]."""
    w, V = np.linalg.eigh(cost.Qx)
    Lx = np.sqrt(np.maximum(w, 0))[:, None] * V.T
    w, V = np.linalg.eigh(cost.Qu)
    Lu = np.sqrt(w)[:, None] * V.T
    x, u = ca.SX.sym("x", cost.nx), ca.SX.sym("u", cost.nu)
    r = ca.vertcat(ca.mtimes(ca.DM(Lx), x - cost.x_target), ca.mtimes(ca.DM(Lu), u - cost.u_target))
    return CasadiCost(ca.Function("quadratic_residual", [x, u], [r]), least_squares=True)


def test_the_quadratic_cost_as_a_casadi_cost_gives_em_the_same_controller():
    rng = np.random.default_rng(5)
    model = rand_model(rng, K, NX, NU, 1, noise=0.05, measurement_variance=0.1)
    quad = QuadraticCost(np.diag([1.0, 0.5, 0.0]), 0.1 * np.eye(NU), np.ones(NX), np.zeros(NU))
    cas = quadratic_as_casadi(quad)
    X, U = rng.normal(size=(3, K + 1, NX)), rng.normal(size=(3, K, NU))
    np.testing.assert_allclose(cas.stage_costs(X, U), quad.stage_costs(X, U), rtol=1e-12)
    ctl = LinearGaussianController.constant(K, NX, NU, variance=0.3).with_params(
        F=0.2 * rng.normal(size=(K, NU, NX)), e=rng.normal(size=(K, NU)))
    opt = EMTrajectoryOptimizer(quad, EMSettings(cost_weight=0.5))
    a, _ = opt.fit(model, ctl, iterations=3)
    b, hist = opt.fit(model, ctl, iterations=3, cost=cas)
    np.testing.assert_allclose(b.F, a.F, atol=1e-6)
    np.testing.assert_allclose(b.e, a.e, atol=1e-6)
    assert predicted_cost_to_go(model, b, cas) == pytest.approx(predicted_cost_to_go(model, b, quad), rel=1e-10)
    assert hist.to_dicts()[-1]["predicted_cost"] == pytest.approx(predicted_cost_to_go(model, b, quad), rel=1e-10)


def test_predicted_cost_with_a_final_term_matches_monte_carlo():
    """A quadratic least-squares cost with a final term: the folded expansion's expectation is exact."""
    rng = np.random.default_rng(6)
    model = rand_model(rng, K, NX, NU, 1, noise=0.05, measurement_variance=0.2)
    x, u = ca.SX.sym("x", NX), ca.SX.sym("u", NU)
    r = ca.vertcat(x[0] - 1.0, 0.5 * x[1] + x[2], 0.3 * u)
    rK = ca.vertcat(2.0 * x[0] - x[2], x[1] + 0.5)
    cost = CasadiCost(ca.Function("r", [x, u], [r]), ca.Function("rK", [x], [rK]), least_squares=True)
    ctl = LinearGaussianController.constant(K, NX, NU, variance=0.3).with_params(
        F=0.3 * rng.normal(size=(K, NU, NX)), e=rng.normal(size=(K, NU)))
    V = predicted_cost_to_go(model, ctl, cost)
    n = 200_000
    xs = model.x1_mean + rng.normal(size=(n, NX)) @ np.linalg.cholesky(model.x1_cov).T
    states, actions = [xs], []
    for k in range(K):
        xm = xs + np.sqrt(0.2) * rng.normal(size=xs.shape)
        us = xm @ ctl.F[k].T + ctl.e[k] + rng.normal(size=(n, NU)) @ ctl.chol[k]
        w = rng.multivariate_normal(np.zeros(NX), model.Sigma_P[k, :NX, :NX], size=n)
        xs = xs @ model.Ad[k].T + us @ model.Bd[k].T + model.cd[k] + w
        states.append(xs)
        actions.append(us)
    total = cost.stage_costs(np.stack(states, 1), np.stack(actions, 1)).sum(axis=1)
    assert V == pytest.approx(total.mean(), rel=5e-3)
    # and expand_along the controller's mean is what the prediction used
    exp = expand_along(cost, model, ctl)
    assert exp.C.shape == (K, NX + NU, NX + NU) and exp.rows == NX + NU


@pytest.mark.parametrize("kwargs, match", [
    (dict(hessian="gauss-newton"), "needs a least-squares cost"),
    (dict(hessian="bfgs", least_squares=True), "hessian: unknown value 'bfgs'"),
    (dict(params=[1.0]), "params: the cost functions take 2 finite parameters"),
])
def test_casadi_cost_refuses_bad_options(kwargs, match):
    x, u, p = ca.SX.sym("x", NX), ca.SX.sym("u", NU), ca.SX.sym("p", 2)
    f = ca.Function("l", [x, u, p], [ca.sumsqr(x) + ca.sumsqr(u) + ca.sumsqr(p)])
    with pytest.raises(UsageError, match=match):
        CasadiCost(f, params=kwargs.pop("params", [0.0, 0.0]), **kwargs)


def test_casadi_cost_refuses_a_residual_without_least_squares_and_bad_shapes():
    x, u = ca.SX.sym("x", NX), ca.SX.sym("u", NU)
    with pytest.raises(UsageError, match="must return a scalar cost"):
        CasadiCost(ca.Function("r", [x, u], [ca.vertcat(x, u)]))
    cost = CasadiCost(ca.Function("l", [x, u], [ca.sumsqr(x)]))
    with pytest.raises(UsageError, match=r"states \[\.\.\., K\+1, 3\] and actions"):
        cost.stage_costs(np.zeros((2, 5, NX)), np.zeros((2, 5, NU)))
    with pytest.raises(UsageError, match="NaN or infinite"):
        cost.expand(np.full((K + 1, NX), np.nan), np.zeros((K, NU)))
