"""The exact success probability (emgps_casadi.evaluation.success_probability) against quadrature and Monte Carlo."""

import numpy as np
import pytest
from scipy import integrate, stats

from emgps_casadi import UsageError
from emgps_casadi.errors import NumericalError
from emgps_casadi.config import Task
from emgps_casadi.evaluation.success_probability import ellipse_pair_probability, success_test_moments
from emgps_casadi.tasks import exact_linear_model, system_of
from emgps_casadi.evaluation.yardsticks import exact_model_optimum, noise_blind_lqr

POS, POS_R, ACT, ACT_R = (5.0, 20.0), (0.8, 2.0), (0.0, 0.0), (0.4, 1.5)


def ellipse_mass(mean, cov, center, radii):
    """P(z in the axis-aligned ellipse) for z ~ N(mean, cov) by scipy's adaptive 2-d quadrature."""
    pdf = stats.multivariate_normal(mean, cov).pdf
    (cx, cy), (rx, ry) = center, radii
    half = lambda x: ry * np.sqrt(max(0.0, 1 - ((x - cx) / rx) ** 2))  # noqa: E731
    val, _ = integrate.dblquad(lambda y, x: pdf([x, y]), cx - rx, cx + rx, lambda x: cy - half(x),
                               lambda x: cy + half(x), epsabs=1e-11, epsrel=1e-10)
    return val


def test_independent_blocks_give_the_product_of_two_quadratures():
    rng = np.random.default_rng(3)
    Ap, Au = rng.normal(size=(2, 2)), rng.normal(size=(2, 2))
    Cp, Cu = 0.3 * Ap @ Ap.T + 0.1 * np.eye(2), 0.05 * Au @ Au.T + 0.02 * np.eye(2)
    mean = np.array([5.4, 19.0, 0.1, -0.4])
    cov = np.block([[Cp, np.zeros((2, 2))], [np.zeros((2, 2)), Cu]])
    expected = ellipse_mass(mean[:2], Cp, POS, POS_R) * ellipse_mass(mean[2:], Cu, ACT, ACT_R)
    assert ellipse_pair_probability(mean, cov, POS, POS_R, ACT, ACT_R) == pytest.approx(expected, abs=1e-7)
    # a centred isotropic pair: (1 - e^{-r²/2σ²}) per block
    iso = ellipse_pair_probability([5, 20, 0, 0], np.diag([0.49, 0.49, 0.09, 0.09]), POS, (0.8, 0.8), ACT, (0.4, 0.4))
    assert iso == pytest.approx((1 - np.exp(-0.64 / 0.98)) * (1 - np.exp(-0.16 / 0.18)), abs=1e-12)


def test_correlated_blocks_match_a_large_monte_carlo_count():
    rng = np.random.default_rng(0)
    A = rng.normal(size=(4, 4))
    cov, mean = 0.1 * A @ A.T + 0.05 * np.eye(4), np.array([5.3, 19.5, 0.2, -0.3])
    p = ellipse_pair_probability(mean, cov, POS, POS_R, ACT, ACT_R)
    z = mean + rng.standard_normal((2_000_000, 4)) @ np.linalg.cholesky(cov).T
    hit = (((z[:, 0] - 5) / 0.8) ** 2 + ((z[:, 1] - 20) / 2) ** 2 <= 1) & ((z[:, 2] / 0.4) ** 2 + (z[:, 3] / 1.5) ** 2 <= 1)
    se = np.sqrt(hit.mean() * (1 - hit.mean()) / hit.size)
    assert abs(p - hit.mean()) < 4 * se


def simulate_success(task, controller, condition, n, seed):
    """The success test counted on n rollouts of the exact linear model (states, noise and all drawn here)."""
    A, B, c = exact_linear_model(task)
    rng = np.random.default_rng(seed)
    m1, P1 = task.initial_moments(condition)
    lam, V = np.linalg.eigh(P1)  # P1 is singular (the velocities start known)
    x = m1 + rng.standard_normal((n, 4)) @ (V * np.sqrt(np.maximum(lam, 0.0))).T
    K, v = task.horizon, task.noise.variance
    for k in range(K - 1):
        w = rng.standard_normal((n, 2)) @ np.linalg.cholesky(controller.cov[k]).T
        u = (x + np.sqrt(v) * rng.standard_normal((n, 4))) @ controller.F[k].T + controller.e[k] + w
        x = x @ A.T + u @ B.T + c
    # x is now x_{K-1} (0-based), u the action before it: the paper's x_K and u_{K-1}
    return (((x[:, 0] - 5) / 0.8) ** 2 + ((x[:, 1] - 20) / 2) ** 2 <= 1) & ((u[:, 0] / 0.4) ** 2 + (u[:, 1] / 1.5) ** 2 <= 1)


def test_the_success_probability_of_controllers_on_the_point_mass_matches_1e5_rollouts(oracle):
    task = Task()
    system = system_of(task)
    ridge = oracle.controller.F.copy()
    ridge[task.horizon - 2] *= 2.0  # the tested action's gain, doubled: a point lower on the success ridge
    controllers = {"oracle": oracle.controller, "lqr": noise_blind_lqr(task, 0).controller,
                   "ridge": oracle.controller.with_params(F=ridge)}
    exact = {name: system.success_probability(ctl, 0) for name, ctl in controllers.items()}
    assert exact["oracle"] > 0.6 and exact["lqr"] < 0.01 and exact["ridge"] < exact["oracle"] - 0.2
    for i, (name, ctl) in enumerate(controllers.items()):
        count = simulate_success(task, ctl, 0, 100_000, seed=10 + i).mean()
        assert abs(exact[name] - count) < 0.005, (name, exact[name], count)


def test_the_moments_match_the_closed_loop_and_bad_inputs_are_named(oracle):
    task = Task()
    A, B, c = exact_linear_model(task)
    ctl = oracle.controller
    m1, P1 = task.initial_moments(0)
    mean, cov = success_test_moments(A, B, c, ctl, m1, P1, task.noise.variance)
    assert np.all(np.linalg.eigvalsh(cov) > 0)
    with pytest.raises(UsageError, match=r"A, B, c must be \[4, 4\], \[4, 2\], \[4\]"):
        success_test_moments(A[:2], B, c, ctl, m1, P1, 0.3)
    with pytest.raises(UsageError, match="^mean: must be finite"):
        ellipse_pair_probability(np.full(4, np.nan), cov, POS, POS_R, ACT, ACT_R)
    # the tested action a function of the position (a diverging controller's case): the limit, against
    # a Monte-Carlo count of the same degenerate Gaussian, where it used to raise
    det = cov.copy()
    det[2:, 2:] = det[2:, :2] @ np.linalg.solve(det[:2, :2], det[:2, 2:])
    rng = np.random.default_rng(5)
    pos = rng.multivariate_normal(mean[:2], det[:2, :2], size=200_000)
    act = mean[2:] + (pos - mean[:2]) @ np.linalg.solve(det[:2, :2], det[:2, 2:])
    inside = lambda z, c, r: np.sum(((z - np.asarray(c)) / np.asarray(r)) ** 2, axis=1) <= 1  # noqa: E731
    count = np.mean(inside(pos, POS, POS_R) & inside(act, ACT, ACT_R))
    assert ellipse_pair_probability(mean, det, POS, POS_R, ACT, ACT_R) == pytest.approx(count, abs=0.01)
    # a system without an exact linear model has none
    assert system_of(Task().replace(physics__walls=True)).success_probability(ctl, 0) is None


def test_a_position_confined_to_a_line_is_the_limit_and_an_indefinite_one_is_named():
    """A diverging controller's tested position lies (nearly) on a line: entries of 1e60 whose smaller
    eigenvalue is rounding, of either sign. That is the limit of a singular Gaussian, checked against a
    Monte-Carlo count of the same singular Gaussian, where it used to raise; an indefinite matrix raises."""
    rng = np.random.default_rng(7)
    v, a, sigma = np.array([0.6, 0.8]), np.array([0.3, -0.5]), 0.7  # p = m_p + σ z v, u = m_u + σ z a + ε
    Su = np.diag([0.02, 0.3])
    mean = np.array([5.1, 19.6, 0.05, 0.2])
    cov = sigma**2 * np.block([[np.outer(v, v), np.outer(v, a)], [np.outer(a, v), np.outer(a, a)]])
    cov[2:, 2:] += Su
    z = rng.normal(size=200_000)
    pos = mean[:2] + sigma * z[:, None] * v
    act = mean[2:] + sigma * z[:, None] * a + rng.multivariate_normal(np.zeros(2), Su, size=z.size)
    inside = lambda w, c, r: np.sum(((w - np.asarray(c)) / np.asarray(r)) ** 2, axis=1) <= 1  # noqa: E731
    count = np.mean(inside(pos, POS, POS_R) & inside(act, ACT, ACT_R))
    assert 0.2 < count < 0.9
    for rounding in (0.0, -1e-13, 1e-13):  # the small eigenvalue exactly 0, or rounding either side
        c = cov.copy()
        c[:2, :2] += rounding * np.outer([0.8, -0.6], [0.8, -0.6])
        assert ellipse_pair_probability(mean, c, POS, POS_R, ACT, ACT_R) == pytest.approx(count, abs=0.01)
    # the scale of a diverged rollout: no raise, and (far from the ellipses) no mass
    huge = 1e60 * cov
    huge[:2, :2] -= 1e43 * np.outer([0.8, -0.6], [0.8, -0.6])
    assert ellipse_pair_probability(mean, huge, POS, POS_R, ACT, ACT_R) == pytest.approx(0.0, abs=1e-6)
    # singular to working precision, yet its Cholesky factorisation succeeds by rounding (smaller
    # eigenvalue 4e64 against 3e81) while an LU solve meets an exact zero pivot: as a diverged
    # controller's exact moments once were
    w = np.array([0.05, 0.25])
    line = 1e83 * sigma**2 * np.block([[np.outer(w, w), np.outer(w, a)], [np.outer(a, w), np.outer(a, a)]])
    line[2:, 2:] += 1e83 * Su
    scaled = line[:2, :2] / np.outer(POS_R, POS_R)  # as the function sees it, the ellipse a unit disk
    np.linalg.cholesky(scaled)
    with pytest.raises(np.linalg.LinAlgError):
        np.linalg.solve(scaled, np.eye(2))
    assert ellipse_pair_probability(mean, line, POS, POS_R, ACT, ACT_R) == pytest.approx(0.0, abs=1e-6)
    bad = cov.copy()
    bad[:2, :2] = np.array([[1.0, 0.0], [0.0, -0.5]])
    with pytest.raises(NumericalError, match="tested position's covariance is not positive semi-definite"):
        ellipse_pair_probability(mean, bad, POS, POS_R, ACT, ACT_R)
