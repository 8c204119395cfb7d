"""LinearGaussianController: validation, sampling moments, flat parameters; the starting controllers."""

import numpy as np
import pytest

from emgps_casadi.config import Task
from emgps_casadi.controllers import LinearGaussianController, theta_step_layout, theta_step_sx
from emgps_casadi.envs import drift_controller, exact_linear_dynamics, proportional_controller


def random_controller(rng, K=3, nx=4, nu=2):
    chol = np.triu(rng.normal(size=(K, nu, nu)))
    idx = np.arange(nu)
    chol[:, idx, idx] = np.abs(chol[:, idx, idx]) + 0.5
    return LinearGaussianController(F=rng.normal(size=(K, nu, nx)), e=rng.normal(size=(K, nu)), chol=chol)


def test_shapes_and_covariance():
    rng = np.random.default_rng(0)
    ctl = random_controller(rng)
    assert (ctl.K, ctl.nu, ctl.nx) == (3, 2, 4)
    for k in range(ctl.K):
        np.testing.assert_allclose(ctl.cov[k], ctl.chol[k].T @ ctl.chol[k])


def test_sampled_moments():
    rng = np.random.default_rng(1)
    ctl = random_controller(rng, K=1)
    x = rng.normal(size=4)
    draws = np.array([ctl.act(0, x, rng) for _ in range(20000)])
    np.testing.assert_allclose(draws.mean(0), ctl.F[0] @ x + ctl.e[0], atol=0.05)
    np.testing.assert_allclose(np.cov(draws.T), ctl.cov[0], rtol=0.05, atol=0.02)


def test_theta_round_trip_and_layout():
    rng = np.random.default_rng(2)
    ctl = random_controller(rng)
    theta = ctl.to_theta()
    lay = theta_step_layout(4, 2)
    assert lay.size == 4 * 2 + 2 + 3 and theta.shape == (3 * lay.size,)
    back = LinearGaussianController.from_theta(theta, 3, 4, 2)
    for name in ("F", "e", "chol"):
        np.testing.assert_array_equal(getattr(back, name), getattr(ctl, name))
    # vec F is column-major, vech U row by row over the upper triangle (SPEC §3)
    step0 = theta[: lay.size]
    np.testing.assert_array_equal(step0[lay.F], ctl.F[0].T.reshape(-1))
    np.testing.assert_array_equal(step0[lay.chol], [ctl.chol[0, 0, 0], ctl.chol[0, 0, 1], ctl.chol[0, 1, 1]])
    np.testing.assert_array_equal(step0[lay.diag_positions], np.diag(ctl.chol[0]))


def test_from_covariance():
    rng = np.random.default_rng(3)
    M = rng.normal(size=(2, 2, 2))
    cov = M @ M.transpose(0, 2, 1) + np.eye(2)
    ctl = LinearGaussianController.from_covariance(np.zeros((2, 2, 4)), np.zeros((2, 2)), cov)
    np.testing.assert_allclose(ctl.cov, cov)
    with pytest.raises(ValueError, match="not positive definite"):
        LinearGaussianController.from_covariance(np.zeros((1, 2, 4)), np.zeros((1, 2)), -np.eye(2)[None])


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(F=np.zeros((3, 2, 4)), e=np.zeros((3, 3)), chol=np.tile(np.eye(2), (3, 1, 1))), "e must have shape"),
        (dict(F=np.zeros((3, 2, 4)), e=np.zeros((3, 2)), chol=np.tile(np.eye(3), (3, 1, 1))), "chol must have shape"),
        (dict(F=np.zeros((3, 2, 4)), e=np.zeros((3, 2)), chol=np.tile([[1.0, 0], [1.0, 1.0]], (3, 1, 1))), "upper-triangular"),
        (dict(F=np.zeros((3, 2, 4)), e=np.zeros((3, 2)), chol=np.tile([[1.0, 0], [0, -1.0]], (3, 1, 1))), "positive diagonal"),
        (dict(F=np.full((3, 2, 4), np.nan), e=np.zeros((3, 2)), chol=np.tile(np.eye(2), (3, 1, 1))), "NaN"),
        (dict(F=np.zeros((2, 4)), e=np.zeros((3, 2)), chol=np.tile(np.eye(2), (3, 1, 1))), "3 dimensions"),
    ],
)
def test_validation_errors(kwargs, match):
    with pytest.raises(ValueError, match=match):
        LinearGaussianController(**kwargs)


def test_arrays_are_read_only():
    ctl = LinearGaussianController.constant(2, 4, 2, variance=0.5)
    with pytest.raises(ValueError):
        ctl.F[0, 0, 0] = 1.0


def test_sigma_and_chol_diag_positions_pick_the_factor_entries():
    ctl = random_controller(np.random.default_rng(4), K=3, nx=4, nu=2)
    theta, lay = ctl.to_theta(), ctl.layout
    expected = np.concatenate([[c[0, 0], c[0, 1], c[1, 1]] for c in ctl.chol])
    np.testing.assert_array_equal(theta[lay.sigma_index(3)], expected)
    np.testing.assert_array_equal(theta[lay.chol_diag_index(3)], np.diagonal(ctl.chol, axis1=1, axis2=2).ravel())


def test_theta_step_sx_matches_from_theta():
    import casadi as ca

    K, nx, nu = 2, 3, 3
    ctl = random_controller(np.random.default_rng(5), K=K, nx=nx, nu=nu)
    lay = theta_step_layout(nx, nu)
    th = ca.SX.sym("theta_k", lay.size)
    unpack = ca.Function("unpack", [th], list(theta_step_sx(th, nx, nu)))
    for k, step in enumerate(ctl.to_theta().reshape(K, lay.size)):
        F, e, U = (np.array(v) for v in unpack(step))
        np.testing.assert_array_equal(F, ctl.F[k])
        np.testing.assert_array_equal(e.ravel(), ctl.e[k])
        np.testing.assert_array_equal(U, ctl.chol[k])


def test_proportional_controller_pulls_the_position_to_the_target():
    task = Task()
    ctl = proportional_controller(task, gain=3.0, variance=0.2)
    x = np.array([1.0, 2.0, 7.0, -4.0])
    target = np.array(task.cost.x_target[:2])
    for k in (0, task.horizon - 1):
        np.testing.assert_allclose(ctl.mean(k, x), -3.0 * (x[:2] - target))  # velocities are ignored
    np.testing.assert_allclose(ctl.cov, 0.2 * np.tile(np.eye(2), (task.horizon, 1, 1)))


@pytest.mark.parametrize("actuation", ["velocity", "acceleration"])
def test_drift_controller_reaches_the_target_at_the_last_step(actuation):
    """Open loop on the exact point mass (SPEC §1) from the mean start: the target at step K, not before.

    Under acceleration actuation the velocity formula it replaced ended at [3.96, 5.67].
    """
    task = Task().replace(physics__actuation=actuation)
    A, B, c = exact_linear_dynamics(task)
    ctl = drift_controller(task)
    x = np.mean([cond.mean for cond in task.conditions], axis=0)
    path = []
    for k in range(task.horizon):
        x = A @ x + B @ ctl.mean(k, x) + c
        path.append(x[:2])
    np.testing.assert_allclose(path[-1], task.cost.x_target[:2], atol=1e-9)
    assert np.linalg.norm(path[task.horizon // 2] - np.array(task.cost.x_target[:2])) > 5.0
    assert not np.any(ctl.F)




def test_a_computed_covariance_that_is_not_pd_is_a_numerical_error_that_says_where():
    from emgps_casadi import NumericalError, UsageError

    F, e = np.zeros((2, 1, 1)), np.zeros((2, 1))
    bad = np.array([[[1.0]], [[-1e-3]]])
    with pytest.raises(UsageError, match=r"^cov\[1\] is not positive definite"):
        LinearGaussianController.from_covariance(F, e, bad)  # the caller's input
    with pytest.raises(NumericalError, match=r"^PI²: cov\[1\] is not positive definite") as info:
        LinearGaussianController.from_covariance(F, e, bad, computed_by="PI²")
    assert not isinstance(info.value, ValueError)  # never printed as a user error by the CLI


def test_the_cli_keeps_the_traceback_of_a_numerical_failure(monkeypatch, tmp_path, capsys):
    """A numerical failure deep in a run propagates (a traceback); a user error is one line with status 2."""
    from emgps_casadi import NumericalError, cli

    assert cli.main(["rollout", str(tmp_path / "missing.toml"), "--out", str(tmp_path)]) == 2
    assert "no such task file" in capsys.readouterr().err

    def failing(args):
        raise NumericalError("PI²: cov[3] is not positive definite")

    build = cli.build_parser

    def build_failing():
        parser = build()
        for action in parser._subparsers._group_actions[0].choices.values():
            action.set_defaults(func=failing)
        return parser

    monkeypatch.setattr(cli, "build_parser", build_failing)
    with pytest.raises(NumericalError, match="PI²"):
        cli.main(["rollout", "models/pointmass.toml", "--out", str(tmp_path)])
