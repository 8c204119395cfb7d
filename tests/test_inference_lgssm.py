"""LGSSM / TVLGModel containers and the closed loop of SPEC §3."""

import numpy as np
import pytest

from emgps_casadi.inference import LGSSM, TVLGModel, closed_loop, kalman_smoother
from random_problems import rand_pd, rand_model, rand_controller


def lgssm_arrays(rng, K=3, nx=2, ny=1):
    joint = np.stack([rand_pd(rng, nx + ny) for _ in range(K)])
    return dict(
        A=rng.standard_normal((K, nx, nx)), b=rng.standard_normal((K, nx)),
        C=rng.standard_normal((K, ny, nx)), d=rng.standard_normal((K, ny)),
        Q=joint[:, :nx, :nx], R=joint[:, nx:, nx:], S=joint[:, :nx, nx:],
    )


def test_closed_loop_matches_augmented_noise_map():
    """Π_k from the explicit map ``ζ = Γ z̄ + B^P Uᵀ η + n``, ``η ~ N(0, I)``, ``n ~ N(0, Σ^P)``."""
    rng = np.random.default_rng(0)
    K, nx, nu, ny = 4, 4, 2, 1
    model, ctrl = rand_model(rng, K, nx, nu, ny), rand_controller(rng, K, nx, nu)
    lg = closed_loop(model, ctrl)
    for k in range(K):
        BP = np.vstack([model.Bd[k], model.By[k]])
        # u = F(x + ε) + e + Uᵀη: the measurement noise ε reaches ζ through B^P F
        M = np.hstack([BP @ ctrl.chol[k].T, BP @ ctrl.F[k] @ np.diag(np.sqrt(model.measurement_variance)), np.eye(nx + ny)])
        base = np.eye(nu + nx + nx + ny)
        base[nu + nx :, nu + nx :] = model.Sigma_P[k]
        Pi = M @ base @ M.T
        np.testing.assert_allclose(lg.Q[k], Pi[:nx, :nx], atol=1e-12)
        np.testing.assert_allclose(lg.S[k], Pi[:nx, nx:], atol=1e-12)
        np.testing.assert_allclose(lg.R[k], Pi[nx:, nx:], atol=1e-12)
        # Mean of ζ at a test point x: substitute u = F x + e by hand.
        x = rng.standard_normal(nx)
        u = ctrl.F[k] @ x + ctrl.e[k]
        np.testing.assert_allclose(lg.A[k] @ x + lg.b[k], model.Ad[k] @ x + model.Bd[k] @ u + model.cd[k], atol=1e-12)
        np.testing.assert_allclose(lg.C[k] @ x + lg.d[k], model.Ay[k] @ x + model.By[k] @ u + model.cy[k], atol=1e-12)


def test_closed_loop_keeps_correlation_without_sigma_yd():
    """With ``Σ^yd = 0`` the closed loop still has ``S̃ = Bd Σ Byᵀ ≠ 0`` (SPEC §3)."""
    rng = np.random.default_rng(1)
    K, nx, nu, ny = 3, 2, 1, 1
    m = rand_model(rng, K, nx, nu, ny)
    SP = m.Sigma_P.copy()
    SP[:, :nx, nx:] = 0.0
    SP[:, nx:, :nx] = 0.0
    model = TVLGModel(m.Ad, m.Bd, m.Ay, m.By, m.cd, m.cy, SP, m.x1_mean, m.x1_cov)
    ctrl = rand_controller(rng, K, nx, nu)
    lg = closed_loop(model, ctrl)
    expect = np.einsum("kiu,kuv,kjv->kij", model.Bd, ctrl.cov, model.By)
    np.testing.assert_allclose(lg.S, expect, atol=1e-14)
    assert np.min(np.abs(lg.S)) > 0


def test_closed_loop_moments_match_simulation():
    """Monte-Carlo moments of one closed-loop step using the controller's own sampler."""
    rng = np.random.default_rng(2)
    K, nx, nu, ny = 1, 2, 2, 1
    model, ctrl = rand_model(rng, K, nx, nu, ny), rand_controller(rng, K, nx, nu)
    lg = closed_loop(model, ctrl)
    n = 200_000
    x = np.tile(rng.standard_normal(nx), (n, 1))
    u = ctrl.act(0, x, rng)
    noise = rng.multivariate_normal(np.zeros(nx + ny), model.Sigma_P[0], size=n)
    zeta = np.hstack([x @ model.Ad[0].T + u @ model.Bd[0].T + model.cd[0],
                      x @ model.Ay[0].T + u @ model.By[0].T + model.cy[0]])
    zeta += noise
    Pi = np.block([[lg.Q[0], lg.S[0]], [lg.S[0].T, lg.R[0]]])
    np.testing.assert_allclose(np.cov(zeta.T), Pi, atol=0.03 * np.abs(Pi).max())


def test_lgssm_properties_and_inputs():
    rng = np.random.default_rng(3)
    arr = lgssm_arrays(rng, K=3, nx=2, ny=1)
    lg = LGSSM(**arr)
    assert (lg.K, lg.nx, lg.ny, lg.nu, lg.has_inputs) == (3, 2, 1, 0, False)
    lgu = LGSSM(**arr, B=np.ones((3, 2, 2)))
    assert lgu.nu == 2 and lgu.D.shape == (3, 1, 2) and not lgu.D.any()
    with pytest.raises(ValueError):
        lg.A[0, 0, 0] = 1.0  # frozen arrays


def test_tvlgmodel_properties_and_open_loop():
    rng = np.random.default_rng(4)
    model = rand_model(rng, 3, 4, 2, 1)
    assert (model.K, model.nx, model.nu, model.ny) == (3, 4, 2, 1)
    ol = model.as_lgssm()
    assert ol.nu == 2 and np.allclose(ol.S, model.Sigma_P[:, :4, 4:])
    u = rng.standard_normal((3, 2))
    y = rng.standard_normal((3, 1))
    res = kalman_smoother(ol, y, model.x1_mean, model.x1_cov, u=u)
    # Dense reference from the model's own arrays: every x_1..x_4 and y_1..y_3 is affine in the
    # independent z = [x_1, n_1, n_2, n_3], n_k ~ N(0, Σ^P_k) = [w_k; v_k]; condition on y.
    K, nx, ny = 3, 4, 1
    nz = nx + K * (nx + ny)
    cov_z = np.zeros((nz, nz))
    cov_z[:nx, :nx] = model.x1_cov
    mean_z = np.concatenate([model.x1_mean, np.zeros(K * (nx + ny))])
    Gx, gx = [np.eye(nx, nz)], [np.zeros(nx)]  # x_k = Gx[k] z + gx[k]
    Gy, gy = [], []
    for k in range(K):
        o = nx + k * (nx + ny)
        cov_z[o:o + nx + ny, o:o + nx + ny] = model.Sigma_P[k]
        Ew, Ev = np.zeros((nx, nz)), np.zeros((ny, nz))
        Ew[:, o:o + nx], Ev[:, o + nx:o + nx + ny] = np.eye(nx), np.eye(ny)
        Gy.append(model.Ay[k] @ Gx[k] + Ev)
        gy.append(model.Ay[k] @ gx[k] + model.By[k] @ u[k] + model.cy[k])
        Gx.append(model.Ad[k] @ Gx[k] + Ew)
        gx.append(model.Ad[k] @ gx[k] + model.Bd[k] @ u[k] + model.cd[k])
    Gx, gx, Gy, gy = np.vstack(Gx), np.concatenate(gx), np.vstack(Gy), np.concatenate(gy)
    mx, my = Gx @ mean_z + gx, Gy @ mean_z + gy
    Sxy, Syy = Gx @ cov_z @ Gy.T, Gy @ cov_z @ Gy.T
    gain = Sxy @ np.linalg.inv(Syy)
    post_mean = (mx + gain @ (y.ravel() - my)).reshape(K + 1, nx)
    post_cov = Gx @ cov_z @ Gx.T - gain @ Sxy.T
    np.testing.assert_allclose(res.means, post_mean, rtol=1e-9, atol=1e-10)
    for k in range(K + 1):
        np.testing.assert_allclose(res.covs[k], post_cov[k * nx:(k + 1) * nx, k * nx:(k + 1) * nx], rtol=1e-8, atol=1e-10)
    for k in range(K):
        cross = post_cov[(k + 1) * nx:(k + 2) * nx, k * nx:(k + 1) * nx]  # Cov(x_{k+1}, x_k | y)
        np.testing.assert_allclose(res.cross_covs[k], cross, rtol=1e-8, atol=1e-10)
    r = y.ravel() - my
    dense_ll = -0.5 * (r @ np.linalg.solve(Syy, r) + np.linalg.slogdet(2 * np.pi * Syy)[1])
    assert res.loglik == pytest.approx(dense_ll, rel=1e-10, abs=1e-10)


@pytest.mark.parametrize("name, mutate, message", [
    ("A", lambda a: a.update(A=a["A"][:, :, :1]), r"LGSSM\.A must have shape"),
    ("b", lambda a: a.update(b=a["b"][:2]), r"LGSSM\.b: must have shape \(3, 2\)"),
    ("C", lambda a: a.update(C=np.where(True, np.nan, a["C"])), r"LGSSM\.C: must be finite, got NaN"),
    ("R", lambda a: a.update(R=-a["R"]), r"not positive semi-definite"),
    ("Q", lambda a: a["Q"].__setitem__((1, 0, 1), a["Q"][1, 0, 1] + 1.0),
     r"\[\[Q, S\], \[Sᵀ, R\]\]\[1\] is not symmetric"),
    ("S", lambda a: a.update(S=10.0 * a["S"] + 10.0), r"\[\[Q, S\], \[Sᵀ, R\]\]\[0\] is not positive semi-definite"),
])
def test_lgssm_validation_names_array_and_index(name, mutate, message):
    arr = lgssm_arrays(np.random.default_rng(5))
    mutate(arr)
    with pytest.raises(ValueError, match=message):
        LGSSM(**arr)


def test_lgssm_rejects_singular_R():
    arr = lgssm_arrays(np.random.default_rng(6))
    arr["R"] = np.zeros_like(arr["R"])
    arr["S"] = np.zeros_like(arr["S"])
    with pytest.raises(ValueError, match=r"LGSSM\.R\[0\] is not positive definite"):
        LGSSM(**arr)


def test_tvlgmodel_validation():
    rng = np.random.default_rng(7)
    m = rand_model(rng, 3, 2, 1, 1)
    fields = dict(Ad=m.Ad, Bd=m.Bd, Ay=m.Ay, By=m.By, cd=m.cd, cy=m.cy, Sigma_P=m.Sigma_P,
                  x1_mean=m.x1_mean, x1_cov=m.x1_cov)
    bad = dict(fields, Sigma_P=m.Sigma_P - 2.0 * np.eye(3))
    with pytest.raises(ValueError, match=r"TVLGModel\.Sigma_P\[0\] is not positive semi-definite"):
        TVLGModel(**bad)
    with pytest.raises(ValueError, match=r"TVLGModel\.By: must have shape \(3, 1, 1\)"):
        TVLGModel(**dict(fields, By=m.By[:, :, :0]))
    with pytest.raises(ValueError, match=r"TVLGModel\.x1_cov"):
        TVLGModel(**dict(fields, x1_cov=-np.eye(2)))
    # A singular initial covariance is allowed (SPEC §1: P^c = diag(0.1, 0.1, 0, 0)).
    TVLGModel(**dict(fields, x1_cov=np.diag([0.1, 0.0])))


def test_closed_loop_rejects_mismatched_controller():
    rng = np.random.default_rng(8)
    model = rand_model(rng, 3, 2, 1, 1)
    with pytest.raises(ValueError, match="does not match"):
        closed_loop(model, rand_controller(rng, 4, 2, 1))
