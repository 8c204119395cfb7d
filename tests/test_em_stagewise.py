"""The stage-wise Newton step (Riccati recursion on the filter's stages) against the dense Hessian.

:mod:`emgps_casadi.em.stagewise` never forms ``∇²L``; it must give the same step as a dense solve
with :class:`~emgps_casadi.inference.FilterHessian`'s exact Hessian, the same diagonal blocks, and
refuse exactly where the damped model is not concave.
"""

import numpy as np
import pytest

from emgps_casadi.controllers import theta_step_layout
from emgps_casadi.em import EMSettings
from emgps_casadi.em.stagewise import diagonal_blocks, in_coordinates, riccati_step, stagewise_levenberg_marquardt
from emgps_casadi.em.steps import mean_centred_blocks, mean_centred_coordinates
from emgps_casadi.errors import UsageError
from emgps_casadi.inference import filter_hessian
from random_problems import rand_controller, rand_model

SHAPES = [(5, 3, 2, 1, 2), (7, 4, 2, 1, 3), (4, 2, 1, 1, 1)]


def problem(seed, K, nx, nu, ny, N):
    rng = np.random.default_rng(seed)
    model, ctrl = rand_model(rng, K, nx, nu, ny), rand_controller(rng, K, nx, nu)
    model = model.replace(measurement_variance=rng.uniform(0.0, 0.3, nx))
    return model, ctrl, rng.standard_normal((N, K, ny))


def dense_and_stagewise(seed, K, nx, nu, ny, N):
    model, ctrl, y = problem(seed, K, nx, nu, ny, N)
    fh = filter_hessian(K, nx, nu, ny)
    lay = theta_step_layout(nx, nu)
    local = np.arange(lay.e.stop)  # F and e of each step, as the Newton step moves them
    index = (np.arange(K)[:, None] * lay.size + local).ravel()
    L, g, H = fh(ctrl, model, y, index=index)
    sm = fh.stage_model(ctrl, model, y, local=local)
    return model, ctrl, y, (L, g, H), sm, index


@pytest.mark.parametrize("shape", SHAPES)
def test_the_stage_model_has_the_dense_value_gradient_and_diagonal_blocks(shape):
    K = shape[0]
    _, _, _, (L, g, H), sm, _ = dense_and_stagewise(11, *shape)
    q = sm.grad.shape[1]
    assert sm.L == pytest.approx(L, abs=1e-12 * max(1.0, abs(L)))
    np.testing.assert_allclose(sm.grad.ravel(), g, atol=1e-12 * np.abs(g).max())
    blocks = np.array([H[k * q:(k + 1) * q, k * q:(k + 1) * q] for k in range(K)])
    np.testing.assert_allclose(diagonal_blocks(sm), blocks, atol=1e-10 * np.abs(H).max())


@pytest.mark.parametrize("shape", SHAPES)
def test_the_riccati_step_is_the_dense_damped_newton_step(shape):
    _, _, _, (L, g, H), sm, _ = dense_and_stagewise(3, *shape)
    K, q = sm.grad.shape
    rng = np.random.default_rng(0)
    D2 = np.abs(np.diag(H)) * rng.uniform(0.5, 2.0, g.size)
    # the smallest damping t·D² that makes −H + t D² positive definite, then a little more
    t0 = max(0.0, -np.linalg.eigvalsh(-H / np.sqrt(np.outer(D2, D2))).min())
    t = t0 + 0.3
    d, pred = riccati_step(sm, (t * D2).reshape(K, q))
    ref = np.linalg.solve(-H + t * np.diag(D2), g)
    np.testing.assert_allclose(d.ravel(), ref, atol=1e-9 * np.abs(ref).max())
    assert pred == pytest.approx(g @ ref + 0.5 * ref @ H @ ref, rel=1e-9, abs=1e-12)


def test_the_step_is_refused_exactly_where_the_damped_model_is_not_concave():
    _, _, _, (L, g, H), sm, _ = dense_and_stagewise(5, 7, 4, 2, 1, 3)
    K, q = sm.grad.shape
    D2 = np.abs(np.diag(H))
    t0 = -np.linalg.eigvalsh(-H / np.sqrt(np.outer(D2, D2))).min()
    assert t0 > 0, "the random problem should be indefinite"
    assert riccati_step(sm, ((t0 - 1e-6 * (1 + t0)) * D2).reshape(K, q)) is None
    d, _ = riccati_step(sm, ((t0 + 1e-6 * (1 + t0)) * D2).reshape(K, q))
    assert g @ d.ravel() > 0  # a positive definite system: a rise along ∇L


def test_in_mean_centred_blocks_the_step_is_the_dense_one_in_those_coordinates():
    K, nx, nu, ny, N = 6, 4, 2, 1, 2
    model, ctrl, y, (L, g, H), sm, _ = dense_and_stagewise(8, K, nx, nu, ny, N)
    theta = ctrl.to_theta()
    m1 = model.x1_mean
    Tb = mean_centred_blocks(model.Ad, model.Bd, model.cd, m1, nx, nu)(theta)
    T = mean_centred_coordinates(model.Ad, model.Bd, model.cd, m1, nx, nu)(theta)
    q = Tb.shape[1]
    np.testing.assert_array_equal(T, np.kron(np.eye(K), np.ones((q, q))) * T)  # block-diagonal
    np.testing.assert_array_equal(np.array([T[k * q:(k + 1) * q, k * q:(k + 1) * q] for k in range(K)]), Tb)
    HT, gT = T.T @ H @ T, T.T @ g
    D2 = np.abs(np.diag(HT))
    t = max(0.0, -np.linalg.eigvalsh(-HT / np.sqrt(np.outer(D2, D2))).min()) + 0.5
    d, _ = riccati_step(in_coordinates(sm, Tb), (t * D2).reshape(K, q))
    ref = np.linalg.solve(-HT + t * np.diag(D2), gT)
    np.testing.assert_allclose(d.ravel(), ref, atol=1e-9 * np.abs(ref).max())


def test_the_iteration_raises_the_likelihood_and_keeps_sigma():
    K, nx, nu, ny, N = 6, 4, 2, 1, 3
    model, ctrl, y, _, _, index = dense_and_stagewise(2, K, nx, nu, ny, N)
    fh = filter_hessian(K, nx, nu, ny)
    local = index[index < fh.p]
    theta0 = ctrl.to_theta()
    L0 = fh.loglik(theta0, model, y)
    res = stagewise_levenberg_marquardt(theta0, index, lambda th: fh.stage_model(th, model, y, local=local),
                                        lambda th: fh.loglik(th, model, y), 1e-3, 8)
    assert res.loglik > L0
    assert res.loglik == pytest.approx(fh.loglik(res.theta, model, y), abs=1e-10)
    held = np.setdiff1d(np.arange(theta0.size), index)
    np.testing.assert_array_equal(res.theta[held], theta0[held])
    assert res.hessians >= 1 and any(s["accepted"] for s in res.steps)


def test_unknown_solver_is_named():
    with pytest.raises(UsageError, match="newton_solver"):
        EMSettings(newton_solver="sparse")
