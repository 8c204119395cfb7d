"""The exact Hessian of ``L_θ(Y)`` by the filter's second-order adjoint, against independent computations.

:class:`~emgps_casadi.inference.FilterHessian` assembles ``∇²L`` from per-step derivatives and
NumPy recursions (the reduced Hessian of the Lagrangian); it must equal casadi's own
forward-over-reverse Hessian of the whole unrolled graph (:attr:`SymbolicInference.loglik_hess`),
its value the NumPy Kalman filter's, and its gradient central differences of that value.
"""

import numpy as np
import pytest

from emgps_casadi.errors import UsageError
from emgps_casadi.inference import closed_loop, filter_hessian, kalman_filter, symbolic_inference
from random_problems import rand_controller, rand_model


def problem(seed, K, nx, nu, ny, N):
    rng = np.random.default_rng(seed)
    model, ctrl = rand_model(rng, K, nx, nu, ny), rand_controller(rng, K, nx, nu)
    model = model.replace(measurement_variance=rng.uniform(0.0, 0.3, nx))  # F ϖ Fᵀ in the loop
    return model, ctrl, rng.standard_normal((N, K, ny))


@pytest.mark.parametrize("K, nx, nu, ny, N", [(4, 3, 2, 2, 1), (6, 4, 2, 1, 3), (5, 2, 1, 1, 4)])
def test_equals_casadi_hessian_of_the_unrolled_graph(K, nx, nu, ny, N):
    model, ctrl, y = problem(K + N, K, nx, nu, ny, N)
    L, g, H = filter_hessian(K, nx, nu, ny)(ctrl, model, y)
    si = symbolic_inference(K, nx, nu, ny, N=N)
    Lr, gr, Hr = (np.asarray(v, float) for v in si.loglik_hess(*si.inputs(ctrl, model, y)))
    ref = np.sum(kalman_filter(closed_loop(model, ctrl), y, model.x1_mean, model.x1_cov).loglik)
    assert L == pytest.approx(ref, abs=1e-9)
    scale = np.abs(Hr).max()
    np.testing.assert_allclose(g, gr.ravel(), atol=1e-10 * max(1.0, np.abs(gr).max()))
    np.testing.assert_allclose(H, Hr, atol=1e-10 * scale)
    np.testing.assert_array_equal(H, H.T)


def test_a_block_equals_the_full_hessians_and_the_gradient_central_differences():
    K, nx, nu, ny, N = 5, 4, 2, 1, 2
    model, ctrl, y = problem(7, K, nx, nu, ny, N)
    fh = filter_hessian(K, nx, nu, ny)
    _, g, H = fh(ctrl, model, y)
    idx = np.sort(np.random.default_rng(0).choice(g.size, 17, replace=False))
    Lb, gb, Hb = fh(ctrl, model, y, index=idx)
    np.testing.assert_allclose(Hb, H[np.ix_(idx, idx)], atol=1e-12 * np.abs(H).max())
    np.testing.assert_allclose(gb, g[idx], atol=1e-12 * np.abs(g).max())
    theta, h = ctrl.to_theta(), 1e-6
    L = lambda t: fh(t, model, y, index=idx[:1])[0]  # noqa: E731
    fd = [(L(theta + h * e) - L(theta - h * e)) / (2 * h) for e in np.eye(theta.size)[idx]]
    np.testing.assert_allclose(gb, fd, rtol=1e-5, atol=1e-6)


def test_bad_input_is_named():
    model, ctrl, y = problem(0, 4, 3, 2, 1, 2)
    fh = filter_hessian(4, 3, 2, 1)
    with pytest.raises(UsageError, match="theta must have"):
        fh(ctrl.to_theta()[:-1], model, y)
    with pytest.raises(UsageError, match="does not match"):
        filter_hessian(5, 3, 2, 1)(rand_controller(np.random.default_rng(1), 5, 3, 2), model, y)
    with pytest.raises(UsageError, match="time order"):
        fh(ctrl, model, y, index=[20, 3])
    with pytest.raises(UsageError, match="K must be a positive integer"):
        filter_hessian(0, 3, 2, 1)
