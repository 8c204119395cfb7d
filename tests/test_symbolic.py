"""Symbolic CasADi graphs against the NumPy twins, central finite differences and each other.

SPEC §4–§5: values of ``L_θ(Y)``, the smoother and ``𝓛(θ, θ^i)`` agree with the numeric code;
gradients and Hessians agree with central differences; the SX and MX constructions agree; and
the Fisher identity ``∇𝓛(θ, θ^i)|_{θ^i} = ∇L_θ(Y)|_{θ^i}`` holds.
"""

from fractions import Fraction

import numpy as np
import pytest

from emgps_casadi.controllers import LinearGaussianController
from emgps_casadi.inference import (
    LGSSM,
    closed_loop,
    expected_loglik,
    expected_moments,
    kalman_filter,
    kalman_smoother,
    pack_lgssm,
    pack_sequences,
    symbolic_inference,
    symbolic_lgssm_loglik,
)
from emgps_casadi.inference import graphs
from emgps_casadi.inference.kernels import kf_step_sx
from emgps_casadi.inference.symbolic import SymbolicInference
from random_problems import rand_pd, rand_model, rand_controller

PM = dict(K=30, nx=4, nu=2, ny=1)
"""Point-mass sizes (SPEC §1)."""


def problem(seed, K, nx, nu, ny, N=1):
    rng = np.random.default_rng(seed)
    model, ctrl = rand_model(rng, K, nx, nu, ny), rand_controller(rng, K, nx, nu)
    y = rng.standard_normal((N, K, ny)) if N > 1 else rng.standard_normal((K, ny))
    return model, ctrl, y


def as_np(x):
    return np.array(x, dtype=float)


def central_jacobian(f, x, cols=None, h=1e-5):
    """Central differences of a vector function ``f`` at ``x`` in the coordinate directions ``cols``."""
    cols = range(x.size) if cols is None else cols
    out = []
    for j in cols:
        dx = np.zeros_like(x)
        dx[j] = h
        out.append((np.atleast_1d(f(x + dx)) - np.atleast_1d(f(x - dx))) / (2 * h))
    return np.array(out).T


def rel_err(a, b):
    return np.linalg.norm(np.asarray(a) - np.asarray(b)) / np.linalg.norm(np.asarray(b))


# -- values against the numeric twins ------------------------------------------------------------
@pytest.mark.parametrize("construction", ["mx", "sx"])
@pytest.mark.parametrize("N", [1, 3])
def test_loglik_and_smoother_equal_numeric(construction, N):
    K, nx, nu, ny = 5, 3, 2, 2
    model, ctrl, y = problem(N, K, nx, nu, ny, N)
    si = symbolic_inference(K, nx, nu, ny, N=N, construction=construction)
    args = si.inputs(ctrl, model, y)
    res = kalman_smoother(closed_loop(model, ctrl), y, model.x1_mean, model.x1_cov)
    total = np.sum(res.loglik)
    assert float(si.loglik(*args)) == pytest.approx(total, abs=1e-10)
    out = si.unpack_smoother(si.smoother(*args))
    np.testing.assert_allclose(out["means"], res.means, atol=1e-10)
    np.testing.assert_allclose(out["covs"], res.covs, atol=1e-10)
    np.testing.assert_allclose(out["cross_covs"], res.cross_covs, atol=1e-10)
    assert out["loglik"] == pytest.approx(total, abs=1e-10)


def test_point_mass_sizes_loglik_gradient_fd():
    """K = 30, nx = 4, nu = 2, ny = 1: value vs NumPy, gradient vs central differences (all 390 θ)."""
    model, ctrl, y = problem(0, **PM)
    si = symbolic_inference(**PM)
    args = si.inputs(ctrl, model, y)
    L, g = si.loglik_grad(*args)
    ref = kalman_filter(closed_loop(model, ctrl), y, model.x1_mean, model.x1_cov).loglik
    assert float(L) == pytest.approx(ref, abs=1e-9)
    theta = args[0]
    fd = central_jacobian(lambda t: float(si.loglik(t, *args[1:])), theta).ravel()
    assert rel_err(as_np(g).ravel(), fd) < 1e-6


def test_point_mass_sizes_covariance_hessian_fd():
    model, ctrl, y = problem(1, **PM)
    si = symbolic_inference(**PM)
    args = si.inputs(ctrl, model, y)
    H = as_np(si.loglik_hess_cov(*args))
    assert H.shape == (si.n_theta, si.sigma_index.size)
    grad = lambda t: as_np(si.loglik_grad(t, *args[1:])[1]).ravel()  # noqa: E731
    fd = central_jacobian(grad, args[0], cols=si.sigma_index)
    assert rel_err(H, fd) < 1e-6
    block = H[si.sigma_index]
    np.testing.assert_allclose(block, block.T, atol=1e-9 * np.abs(block).max())


@pytest.mark.parametrize("construction", ["mx", "sx"])
def test_full_hessian_fd_and_cov_columns(construction):
    K, nx, nu, ny = 3, 2, 2, 1
    model, ctrl, y = problem(2, K, nx, nu, ny)
    si = symbolic_inference(K, nx, nu, ny, construction=construction)
    args = si.inputs(ctrl, model, y)
    L, g, H = si.loglik_hess(*args)
    H = as_np(H)
    grad = lambda t: as_np(si.loglik_grad(t, *args[1:])[1]).ravel()  # noqa: E731
    assert rel_err(H, central_jacobian(grad, args[0])) < 1e-6
    np.testing.assert_allclose(as_np(si.loglik_hess_cov(*args)), H[:, si.sigma_index], rtol=1e-10, atol=1e-10)
    # the mean-parameter block the Newton step uses: the same numbers, fewer directions
    mean = si.mean_index
    assert mean.size + si.sigma_index.size == si.n_theta
    Lm, gm, Hm = (as_np(v) for v in si.loglik_hess_mean(*args))
    np.testing.assert_allclose(Hm, H[np.ix_(mean, mean)], rtol=1e-10, atol=1e-10)
    np.testing.assert_allclose(gm.ravel(), as_np(g).ravel(), rtol=1e-12, atol=1e-12)
    assert float(Lm.ravel()[0]) == pytest.approx(float(as_np(L).ravel()[0]), rel=1e-14)


def test_sx_and_mx_constructions_agree():
    K, nx, nu, ny, N = 6, 4, 2, 1, 2
    model, ctrl_i, y = problem(3, K, nx, nu, ny, N)
    ctrl = rand_controller(np.random.default_rng(33), K, nx, nu)
    mom = expected_moments(kalman_smoother(closed_loop(model, ctrl_i), y, model.x1_mean, model.x1_cov), y)
    mx, sx = (symbolic_inference(K, nx, nu, ny, N=N, construction=c) for c in ("mx", "sx"))
    args = mx.inputs(ctrl, model, y)
    eargs = mx.expected_inputs(ctrl, model, mom)
    for name in ("loglik_grad", "loglik_hess_cov", "smoother"):
        a, b = getattr(mx, name)(*args), getattr(sx, name)(*args)
        for u, v in zip(a if isinstance(a, tuple) else [a], b if isinstance(b, tuple) else [b]):
            np.testing.assert_allclose(as_np(u), as_np(v), rtol=1e-11, atol=1e-11)
    for u, v in zip(mx.expected_hess(*eargs), sx.expected_hess(*eargs)):
        np.testing.assert_allclose(as_np(u), as_np(v), rtol=1e-11, atol=1e-11)


def test_sx_and_mx_agree_at_point_mass_sizes():
    model, ctrl, y = problem(13, **PM)
    mom = expected_moments(kalman_smoother(closed_loop(model, ctrl), y, model.x1_mean, model.x1_cov), y)
    mx, sx = (symbolic_inference(**PM, construction=c) for c in ("mx", "sx"))
    args, eargs = mx.inputs(ctrl, model, y), mx.expected_inputs(ctrl, model, mom)
    for u, v in zip(mx.loglik_grad(*args) + mx.expected_grad(*eargs), sx.loglik_grad(*args) + sx.expected_grad(*eargs)):
        np.testing.assert_allclose(as_np(u), as_np(v), rtol=1e-10, atol=1e-10)


# -- the EM auxiliary function -----------------------------------------------------------------
@pytest.mark.parametrize("construction", ["mx", "sx"])
def test_expected_loglik_value_gradient_hessian(construction):
    K, nx, nu, ny, N = 5, 4, 2, 1, 3
    model, ctrl_i, Y = problem(4, K, nx, nu, ny, N)
    ctrl = rand_controller(np.random.default_rng(44), K, nx, nu)
    mom = expected_moments(kalman_smoother(closed_loop(model, ctrl_i), Y, model.x1_mean, model.x1_cov), Y)
    si = symbolic_inference(K, nx, nu, ny, construction=construction)
    args = si.expected_inputs(ctrl, model, mom)
    Q, g, H = si.expected_hess(*args)
    assert float(Q) == pytest.approx(expected_loglik(model, ctrl, mom), abs=1e-9)
    f = lambda t: float(si.expected(t, *args[1:]))  # noqa: E731
    assert rel_err(as_np(g).ravel(), central_jacobian(f, args[0]).ravel()) < 1e-6
    grad = lambda t: as_np(si.expected_grad(t, *args[1:])[1]).ravel()  # noqa: E731
    Hd = as_np(H)
    assert rel_err(Hd, central_jacobian(grad, args[0])) < 1e-6
    # 𝓛 separates over k (SPEC §5): the Hessian's sparsity is block-diagonal.
    p = si.theta_layout.size
    mask = np.kron(np.eye(K), np.ones((p, p))) > 0
    sp = H.sparsity()
    rows, cols = np.array(sp.get_triplet())
    assert np.all(mask[rows, cols])


def test_q_step_kernel_sums_to_expected():
    K, nx, nu, ny = 4, 4, 2, 1
    model, ctrl, y = problem(5, K, nx, nu, ny)
    mom = expected_moments(kalman_smoother(closed_loop(model, ctrl), y, model.x1_mean, model.x1_cov), y)
    si = symbolic_inference(K, nx, nu, ny)
    theta, mod, mo = si.expected_inputs(ctrl, model, mom)
    p = si.theta_layout.size
    q = [float(si.q_step(theta[k * p:(k + 1) * p], mod[:, k], mo[:, k])) for k in range(K)]
    np.testing.assert_allclose(q, expected_loglik(model, ctrl, mom, per_step=True), atol=1e-10)
    assert si.q_step.is_a("SXFunction")
    mapped = si.q_step.map(K)(theta.reshape(K, p).T, mod, mo)
    assert float(np.sum(as_np(mapped))) == pytest.approx(sum(q), abs=1e-10)


def test_fisher_identity_point_mass_sizes():
    """``∇_θ 𝓛(θ, θ^i)`` at ``θ = θ^i`` equals ``∇_θ L_θ(Y)`` at ``θ^i`` (SPEC §5), N = 2 sequences."""
    model, ctrl, Y = problem(6, **PM, N=2)
    si_L = symbolic_inference(**PM, N=2)
    si_Q = symbolic_inference(**PM)
    mom = expected_moments(kalman_smoother(closed_loop(model, ctrl), Y, model.x1_mean, model.x1_cov), Y)
    gL = as_np(si_L.loglik_grad(*si_L.inputs(ctrl, model, Y))[1]).ravel()
    gQ = as_np(si_Q.expected_grad(*si_Q.expected_inputs(ctrl, model, mom))[1]).ravel()
    assert rel_err(gQ, gL) < 1e-9
    # ...and not at another θ: the identity is specific to θ = θ^i.
    other = rand_controller(np.random.default_rng(66), PM["K"], PM["nx"], PM["nu"])
    gQ2 = as_np(si_Q.expected_grad(*si_Q.expected_inputs(other, model, mom))[1]).ravel()
    gL2 = as_np(si_L.loglik_grad(*si_L.inputs(other, model, Y))[1]).ravel()
    assert rel_err(gQ2, gL2) > 1e-3


# -- layout, caching, generic LGSSM ----------------------------------------------------------------
def test_theta_layout_is_the_controllers():
    """Perturbing one chol entry of θ moves L exactly as rebuilding the controller does."""
    K, nx, nu, ny = 3, 3, 2, 1
    model, ctrl, y = problem(7, K, nx, nu, ny)
    si = symbolic_inference(K, nx, nu, ny)
    theta = ctrl.to_theta()
    j = si.sigma_index[4]
    theta[j] += 0.1
    moved = LinearGaussianController.from_theta(theta, K, nx, nu)
    ref = kalman_filter(closed_loop(model, moved), y, model.x1_mean, model.x1_cov).loglik
    args = si.inputs(theta, model, y)
    assert float(si.loglik(*args)) == pytest.approx(ref, abs=1e-10)
    assert ref != pytest.approx(kalman_filter(closed_loop(model, ctrl), y, model.x1_mean, model.x1_cov).loglik)


def test_factory_caches_per_shape():
    assert symbolic_inference(4, 2, 1, 1) is symbolic_inference(4, 2, 1, 1)
    assert symbolic_inference(4, 2, 1, 1) is not symbolic_inference(4, 2, 1, 1, construction="sx")


def test_disk_cache_loads_instead_of_rebuilding(tmp_path, monkeypatch):
    """A second instance loads the saved Function (building is made to fail), and a new code hash rebuilds."""
    model, ctrl, y = problem(8, 4, 2, 1, 1)
    cold = SymbolicInference(4, 2, 1, 1, cache_dir=tmp_path)
    args = cold.inputs(ctrl, model, y)
    ref = as_np(cold.loglik_hess_cov(*args))
    assert cold.sources["loglik_hess_cov"] == "built"
    (path,) = tmp_path.glob("emgps_loglik_hess_cov_*.casadi")
    stamp = path.stat().st_mtime_ns

    def no_build(self):
        raise AssertionError("the graph was rebuilt")

    monkeypatch.setattr(SymbolicInference, "_loglik_graph", no_build)
    warm = SymbolicInference(4, 2, 1, 1, cache_dir=tmp_path)
    np.testing.assert_array_equal(as_np(warm.loglik_hess_cov(*args)), ref)
    assert warm.sources["loglik_hess_cov"] == "loaded" and "loglik_hess_cov" in warm.build_times
    assert path.stat().st_mtime_ns == stamp
    # negative control: edited graph code (another fingerprint) must not load the old file
    monkeypatch.setattr(graphs, "code_fingerprint", lambda *files: "edited")
    with pytest.raises(AssertionError, match="rebuilt"):
        SymbolicInference(4, 2, 1, 1, cache_dir=tmp_path).loglik_hess_cov


def test_inputs_validation():
    si = symbolic_inference(4, 2, 1, 1)
    model, ctrl, y = problem(9, 4, 2, 1, 1)
    with pytest.raises(ValueError, match="theta must have"):
        si.inputs(np.zeros(3), model, y)
    with pytest.raises(ValueError, match="N=1 sequences"):
        si.inputs(ctrl, model, np.zeros((2, 4, 1)))
    with pytest.raises(ValueError, match="does not match"):
        si.inputs(ctrl.to_theta(), rand_model(np.random.default_rng(0), 4, 3, 1, 1), y)
    with pytest.raises(ValueError, match="construction"):
        SymbolicInference(4, 2, 1, 1, construction="jax")


@pytest.mark.parametrize("construction", ["mx", "sx"])
def test_generic_lgssm_loglik_with_inputs(construction):
    rng = np.random.default_rng(10)
    K, nx, ny, nu, N = 5, 3, 2, 2, 2
    joint = np.stack([rand_pd(rng, nx + ny, 0.5, 0.05) for _ in range(K)])
    lg = LGSSM(
        A=np.eye(nx) + 0.3 * rng.standard_normal((K, nx, nx)), b=rng.standard_normal((K, nx)),
        C=rng.standard_normal((K, ny, nx)), d=rng.standard_normal((K, ny)),
        Q=joint[:, :nx, :nx], R=joint[:, nx:, nx:], S=joint[:, :nx, nx:],
        B=rng.standard_normal((K, nx, nu)), D=rng.standard_normal((K, ny, nu)),
    )
    Y, U = rng.standard_normal((N, K, ny)), rng.standard_normal((N, K, nu))
    m1, P1 = rng.standard_normal(nx), rand_pd(rng, nx)
    f = symbolic_lgssm_loglik(K, nx, ny, nu, N, construction)
    val = float(f(pack_lgssm(lg), pack_sequences(Y), pack_sequences(U), m1, P1))
    assert val == pytest.approx(np.sum(kalman_filter(lg, Y, m1, P1, u=U).loglik), abs=1e-10)


# -- numerically safe measurement update ----------------------------------------------------------
def _exact_posterior_cov(P, C, R):
    """``P - P Cᵀ (C P Cᵀ + R)⁻¹ C P`` in exact rational arithmetic (ny = 2), rounded once at the end."""
    P, C, R = ([[Fraction(float(v)) for v in row] for row in M] for M in (P, C, R))

    def mul(X, Y):
        return [[sum(X[i][k] * Y[k][j] for k in range(len(Y))) for j in range(len(Y[0]))] for i in range(len(X))]

    CP = mul(C, P)
    s = [[a + r for a, r in zip(row, rrow)] for row, rrow in zip(mul(CP, [list(c) for c in zip(*C)]), R)]
    det = s[0][0] * s[1][1] - s[0][1] * s[1][0]
    s_inv = [[s[1][1] / det, -s[0][1] / det], [-s[1][0] / det, s[0][0] / det]]
    X = mul([list(c) for c in zip(*CP)], mul(s_inv, CP))
    return np.array([[float(P[i][j] - X[i][j]) for j in range(len(P))] for i in range(len(P))])


def test_measurement_update_is_accurate_when_the_measurement_is_precise():
    """P_{k|k} of the SX kernel against exact arithmetic, prior variances 1e4..1e8, R 1e-8..1e-6 (SPEC §4).

    Two nearly redundant sensors (rows of ``C`` 1e-2 apart) leave a rounding error in the gain.
    The Joseph form ``(I - GC) P (I - GC)ᵀ + G R Gᵀ`` (as the NumPy twin) is insensitive to it to
    first order: within 3e-12 of the exact value (3e-13 seen). The plain ``P - G C P`` (the
    negative control) is not: over 1e5 times worse on every BLAS kernel tried, 1e3 asserted.
    """
    import casadi as ca

    nx, ny = 3, 2
    P, C, R = ca.SX.sym("P", nx, nx), ca.SX.sym("C", ny, nx), ca.SX.sym("R", ny, ny)
    Z = ca.SX.zeros
    Pf = kf_step_sx(Z(nx, 1), P, Z(ny, 1), Z(nx, nx), Z(nx, 1), C, Z(ny, 1), Z(nx, nx), R, Z(nx, ny))[1]
    update = ca.Function("update", [P, C, R], [Pf])
    rng = np.random.default_rng(0)
    err, err_plain = [], []
    for _ in range(100):
        V = np.linalg.qr(rng.standard_normal((nx, nx)))[0]
        Pn = V @ np.diag(10.0 ** rng.uniform(4, 8, nx)) @ V.T
        Pn = 0.5 * (Pn + Pn.T)
        c = rng.standard_normal((ny, nx))
        Cn, Rn = np.stack([c[0], c[0] + 1e-2 * c[1]]), np.diag(10.0 ** rng.uniform(-8, -6, ny))
        exact = _exact_posterior_cov(Pn, Cn, Rn)
        G = np.linalg.solve(Cn @ Pn @ Cn.T + Rn, Cn @ Pn).T
        plain = Pn - G @ Cn @ Pn
        scale = np.abs(exact).max()
        err.append(np.abs(np.array(update(Pn, Cn, Rn)) - exact).max() / scale)
        err_plain.append(np.abs(0.5 * (plain + plain.T) - exact).max() / scale)
    assert max(err) < 3e-12
    assert max(err_plain) > 1e3 * max(err), (max(err_plain), max(err))
