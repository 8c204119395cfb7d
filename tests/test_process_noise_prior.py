"""The inverse-Wishart prior on the identified process noise (SPEC §2.5 fill): against scipy and a closed form."""

import numpy as np
import pytest
from scipy import stats

from emgps_casadi.dynamics import DynamicsSettings
from emgps_casadi.dynamics.identification import identify, naive_fit
from emgps_casadi.dynamics.likelihood import (
    pack_theta,
    process_noise_log_prior,
    process_noise_log_prior_function,
    process_noise_prior_coefficients,
)
from emgps_casadi.errors import UsageError


def _spd(rng, n):
    X = rng.normal(size=(n, n))
    return X @ X.T + 0.5 * np.eye(n)


def test_the_log_prior_is_scipys_inverse_wishart_up_to_its_constant():
    rng = np.random.default_rng(0)
    nx, nu, nu_w, psi = 3, 2, 7.0, 0.2
    a, b = process_noise_prior_coefficients(nu_w, psi, nx)
    f = process_noise_log_prior_function(nx, nu)
    Qs = [_spd(rng, nx) for _ in range(3)]
    ours = []
    for Q in Qs:
        theta = pack_theta(np.eye(nx), np.zeros((nx, nu)), np.zeros(nx), Q, np.zeros(nx), np.eye(nx))
        graph = float(f(theta, a, b))
        assert graph == pytest.approx(process_noise_log_prior(Q, a, b), rel=1e-12)
        ours.append(graph - stats.invwishart.logpdf(Q, df=nu_w, scale=nu_w * psi * np.eye(nx)))
    np.testing.assert_allclose(ours, ours[0], rtol=0, atol=1e-10)  # differ by the normaliser only
    assert process_noise_prior_coefficients(0.0, psi, nx) == (0.0, 0.0)
    assert process_noise_log_prior(Qs[0], 0.0, 0.0) == 0.0


def _rollouts(rng, A, B, c, Q, N, K, w):
    nx, nu = B.shape
    x = rng.normal(size=(N, nx))
    states, actions = [x], []
    for _ in range(K):
        u = rng.normal(size=(N, nu))
        x = x @ A.T + u @ B.T + c + rng.multivariate_normal(np.zeros(nx), Q, size=N)
        states.append(x)
        actions.append(u)
    X, U = np.stack(states, 1), np.stack(actions, 1)
    return X + np.sqrt(w) * rng.normal(size=X.shape), U


@pytest.mark.parametrize("strength", [0.0, 300.0])
def test_the_map_process_noise_is_the_closed_form_when_the_states_are_nearly_exact(strength):
    """At ϖ → 0 the likelihood is least squares on the states: Q_MAP = (S + ν ψ I) / (n + ν + nx + 1)."""
    rng = np.random.default_rng(3)
    A = np.array([[0.9, 0.1], [-0.2, 0.8]])
    B = np.array([[0.5], [1.0]])
    c = np.array([0.1, -0.05])
    Q = np.array([[0.02, 0.005], [0.005, 0.01]])
    N, K, w, psi = 10, 30, 1e-9, 1e-4
    obs, act = _rollouts(rng, A, B, c, Q, N, K, w)
    s = DynamicsSettings(measurement_variance=w, process_noise_prior_strength=strength, process_noise_prior_scale=psi,
                         ipopt_tolerance=1e-12)
    fit = identify(obs, act, s)
    assert fit.method == "latent-ipopt" and fit.converged
    # independent: ordinary least squares of x_{k+1} on [x_k, u_k, 1], its residual scatter
    Z = np.concatenate([obs[:, :-1], act, np.ones((N, K, 1))], axis=2).reshape(-1, 4)
    Xn = obs[:, 1:].reshape(-1, 2)
    W, *_ = np.linalg.lstsq(Z, Xn, rcond=None)
    E = Xn - Z @ W
    n = N * K
    a, b = process_noise_prior_coefficients(strength, psi, 2)
    expected = (E.T @ E + b * np.eye(2)) / (n + a)
    np.testing.assert_allclose(fit.Q, expected, rtol=2e-4, atol=1e-8)
    np.testing.assert_allclose(fit.A, W[:2].T, rtol=0, atol=1e-4)
    if strength:
        # the prior pulls Q towards ψ: n / (n + ν + nx + 1) of the scatter is left
        assert np.trace(fit.Q) < 0.51 * np.trace(E.T @ E / n)


def test_the_prior_belongs_to_the_latent_ipopt_fit_only():
    with pytest.raises(UsageError, match="process_noise_prior_strength: only the latent-ipopt"):
        DynamicsSettings(measurement_variance=0.3, method="latent-em", process_noise_prior_strength=10.0)
    with pytest.raises(UsageError, match="process_noise_prior_strength"):
        DynamicsSettings(measurement_variance=0.3, process_noise_prior_strength=-1.0)


def test_a_systems_prior_gives_way_to_another_method():
    """The point mass's default prior (its ``dynamics_defaults``) is the latent fit's; asking the task's
    settings for another method drops it instead of refusing a prior nobody asked for."""
    from emgps_casadi.config import Task
    from emgps_casadi.gps import GPSSettings
    from emgps_casadi.gps.loop import dynamics_settings_for
    from emgps_casadi.tasks.pointmass import PointMassSystem

    task = Task()
    latent = DynamicsSettings.for_task(task)
    assert latent.method == "latent-ipopt"
    assert latent.process_noise_prior_strength == PointMassSystem.dynamics_defaults["process_noise_prior_strength"] > 0
    assert latent.process_noise_prior_scale == PointMassSystem.dynamics_defaults["process_noise_prior_scale"]
    naive = DynamicsSettings.for_task(task, method="naive")
    assert naive.method == "naive" and naive.process_noise_prior_strength == 0.0
    # GPS's own regression, as GPS fits it: on the measured states and the planned actions of GPS's buffer
    gps = dynamics_settings_for(task, GPSSettings(identification="gps"))
    assert (gps.method, gps.fit_actions, gps.process_noise_prior_strength) == ("naive", "planned", 0.0)
    assert latent.buffer_length == PointMassSystem.dynamics_defaults["buffer_length"] != gps.buffer_length
    assert gps.buffer_length == DynamicsSettings.buffer_length
    # what the caller sets is still checked
    with pytest.raises(UsageError, match="process_noise_prior_strength: only the latent-ipopt"):
        DynamicsSettings.for_task(task, method="naive", process_noise_prior_strength=10.0)
