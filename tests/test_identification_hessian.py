"""The identification likelihood's second-order adjoint against casadi's exact derivatives of its graph."""

import casadi as ca
import numpy as np
import pytest

from emgps_casadi.dynamics.identification_hessian import IdentificationHessian, IdentificationHessLag
from emgps_casadi.dynamics.likelihood import (identification_layout, identification_loglik_function,
                                              pack_identification_data, process_noise_log_prior_function)


def _problem(nx, nu, K, N, seed):
    """Random data and a random θ away from any optimum (a stable A, well-conditioned covariances)."""
    rng = np.random.default_rng(seed)
    lay = identification_layout(nx, nu)
    theta = 0.3 * rng.standard_normal(lay.size)
    theta[lay.A] = (0.9 * np.eye(nx) + 0.1 * rng.standard_normal((nx, nx))).reshape(-1, order="F")
    theta[lay.diag_LQ] = 0.2 + 0.1 * rng.random(nx)
    theta[lay.diag_LP] = 0.5 + 0.1 * rng.random(nx)
    obs = rng.standard_normal((N, K + 1, nx))
    act = rng.standard_normal((N, K, nu))
    variance = 0.01 + 0.05 * rng.random(nx)  # anisotropic R
    return theta, obs, act, variance


def _casadi_derivatives(theta, obs, act, variance):
    N, K, nu = act.shape
    nx = obs.shape[2]
    f = identification_loglik_function(nx, nu, K, N, np.diag(variance))
    th = ca.MX.sym("theta", theta.size)
    Xm, U = ca.MX.sym("X", nx, (K + 1) * N), ca.MX.sym("U", nu, K * N)
    H, g = ca.hessian(f(th, Xm, U), th)
    Xd, Ud = pack_identification_data(obs, act)
    out = ca.Function("d", [th, Xm, U], [f(th, Xm, U), g, H])(theta, Xd, Ud)
    return float(out[0]), np.asarray(out[1]).reshape(-1), np.asarray(out[2])


@pytest.mark.parametrize("nx, nu, K, N, seed", [(4, 2, 12, 5, 0), (2, 1, 5, 3, 1), (3, 2, 1, 7, 2)])
def test_gradient_and_hessian_equal_casadis_of_the_graph(nx, nu, K, N, seed):
    theta, obs, act, variance = _problem(nx, nu, K, N, seed)
    L_ref, g_ref, H_ref = _casadi_derivatives(theta, obs, act, variance)
    L, g, H = IdentificationHessian(nx, nu, variance)(theta, obs, act)
    assert L == pytest.approx(L_ref, rel=1e-12)
    np.testing.assert_allclose(g, g_ref, rtol=0, atol=1e-10 * np.abs(g_ref).max())
    np.testing.assert_allclose(H, H_ref, rtol=0, atol=1e-10 * np.abs(H_ref).max())
    np.testing.assert_array_equal(H, H.T)


def test_the_ipopt_callback_is_casadis_hessian_of_the_lagrangian_with_the_prior():
    nx, nu, K, N = 4, 2, 6, 3
    theta, obs, act, variance = _problem(nx, nu, K, N, 3)
    a, b, sigma = 11.0, 0.02, 0.7  # an inverse-Wishart prior, an IPOPT objective factor
    f = identification_loglik_function(nx, nu, K, N, np.diag(variance))
    prior = process_noise_log_prior_function(nx, nu)
    th = ca.MX.sym("theta", theta.size)
    Xm, U, sa, sb = ca.MX.sym("X", nx, (K + 1) * N), ca.MX.sym("U", nu, K * N), ca.MX.sym("a"), ca.MX.sym("b")
    obj = -(f(th, Xm, U) + prior(th, sa, sb)) / (N * (K + 1))
    H_ref = np.asarray(ca.Function("h", [th, Xm, U, sa, sb], [ca.hessian(sigma * obj, th)[0]])(
        theta, *pack_identification_data(obs, act), a, b))
    Xd, Ud = pack_identification_data(obs, act)
    p = np.concatenate([Xd.reshape(-1, order="F"), Ud.reshape(-1, order="F"), [a, b]])
    cb = IdentificationHessLag(nx, nu, K, N, variance)
    upper = cb(theta, p, sigma, ca.DM(0, 1))
    assert upper.sparsity() == ca.Sparsity.upper(theta.size)
    H = np.asarray(ca.DM(upper).full())
    H = H + np.triu(H, 1).T
    np.testing.assert_allclose(H, H_ref, rtol=0, atol=1e-10 * np.abs(H_ref).max())
