"""MuJoCo's Reacher-v5 as a system (SPEC §12): kinematics against MuJoCo, the environment's
conditions and counters, the cost's expansion, and the simulator's derivatives."""

import dataclasses
import warnings
from pathlib import Path

import gymnasium as gym
import mujoco
import numpy as np
import pytest
from finite_differences import numerical_gradient_hessian

from emgps_casadi.envs.reacher import (
    Reacher,
    ReacherCondition,
    ReacherCost,
    SimulatorDerivatives,
    check_target,
    cost_functions,
    fingertip,
    fingertip_function,
    reacher_geometry,
    reacher_model,
)
from emgps_casadi.errors import UsageError

TARGET = np.array([0.08, 0.12])


def mujoco_fingertip(q, target=(0.1, -0.1)):
    """The fingertip and target bodies' xpos after mj_forward, on a fresh MjData."""
    m = reacher_model()
    d = mujoco.MjData(m)
    d.qpos[:] = [q[0], q[1], *target]
    mujoco.mj_forward(m, d)
    return d.body("fingertip").xpos.copy(), d.body("target").xpos.copy()


@pytest.fixture(scope="module")
def nominal():
    """A 12-step mean trajectory of the noiseless environment under smooth interior torques."""
    env = Reacher(noise=0.0)
    _, info = env.reset(seed=0, options={"x0": [0.3, 0.8, 0.5, -1.0], "target": TARGET})
    k = np.arange(12)
    U = 0.6 * np.stack([np.sin(0.5 * k), np.cos(0.3 * k)], axis=1)
    X = [info["state"]]
    for u in U:
        X.append(env.step(u)[4]["state"])
    return np.array(X), U


def env_step(env, x, u, target=TARGET):
    env.reset(options={"x0": x, "target": target})
    return env.step(u)[4]["state"]


# -- model ------------------------------------------------------------------------------------
def test_geometry_read_from_the_model():
    g = reacher_geometry()
    assert (g.l1, g.l2) == pytest.approx((0.1, 0.11), abs=1e-15)
    assert g.elbow_range == (-3.0, 3.0) and g.shoulder_range is None
    assert g.target_range == ((-0.27, 0.27), (-0.27, 0.27))
    # the elbow limit leaves a small disc around the shoulder out of reach
    assert g.inner_reach == pytest.approx(np.sqrt(0.1**2 + 0.11**2 + 2 * 0.1 * 0.11 * np.cos(3.0)))


def test_fingertip_matches_mujoco_xpos():
    rng = np.random.default_rng(0)
    f = fingertip_function()
    for _ in range(20):
        q = np.array([rng.uniform(-7, 7), rng.uniform(-3, 3)])
        tip, _ = mujoco_fingertip(q)
        x = np.concatenate([q, rng.normal(size=2)])
        np.testing.assert_allclose(fingertip(x), tip[:2], rtol=0, atol=1e-14)
        np.testing.assert_allclose(fingertip(q), tip[:2], rtol=0, atol=1e-14)
        np.testing.assert_allclose(np.asarray(f(x)).ravel(), tip[:2], rtol=0, atol=1e-14)
        assert tip[2] == pytest.approx(reacher_geometry().height)
    qs = rng.uniform(-3, 3, size=(5, 3, 2))
    assert fingertip(qs).shape == (5, 3, 2)


def test_policy_input_is_the_fingertip_relative_to_the_target_and_its_velocity_from_mujoco():
    """Reacher's policy input against MuJoCo's own kinematics: the fingertip body's xpos minus the
    target, and its linear velocity from the body's Jacobian (``mj_jacBody``) times q̇."""
    from emgps_casadi.config import load_task
    from emgps_casadi.tasks import system_of

    system = system_of(load_task(Path(__file__).resolve().parents[1] / "models" / "reacher_ring.toml"))
    m, rng = reacher_model(), np.random.default_rng(3)
    for c in system.conditions:
        target = np.asarray(system.task.conditions[c].target)
        inp = system.policy_input(c)
        X = np.column_stack([rng.uniform(-7, 7, 6), rng.uniform(-3, 3, 6), rng.normal(size=(6, 2))])
        features = inp(X)
        assert features.shape == (6, 8)
        np.testing.assert_array_equal(features[:, :4], X)
        for x, f in zip(X, features):
            d = mujoco.MjData(m)
            d.qpos[:2], d.qvel[:2] = x[:2], x[2:]
            mujoco.mj_forward(m, d)
            jacp = np.zeros((3, m.nv))
            mujoco.mj_jacBody(m, d, jacp, None, m.body("fingertip").id)
            np.testing.assert_allclose(f[4:6], d.body("fingertip").xpos[:2] - target, rtol=0, atol=1e-14)
            np.testing.assert_allclose(f[6:], (jacp @ d.qvel)[:2], rtol=0, atol=1e-13)
        np.testing.assert_allclose(inp(X[0]), features[0], rtol=0, atol=0)  # one measurement as a batch's row
    with pytest.raises(UsageError, match=r"expected measured states \[..., 4\]"):
        system.policy_input(0)(np.zeros((3, 6)))


def test_fingertip_refuses_bad_input():
    with pytest.raises(UsageError, match="shape"):
        fingertip(np.zeros(3))
    with pytest.raises(UsageError, match="NaN"):
        fingertip([0.0, np.nan])


# -- conditions -------------------------------------------------------------------------------
@pytest.mark.parametrize("target, words", [((0.2, 0.1), "0.2236"), ((0.01, 0.0), "elbow limit"),
                                           ((np.nan, 0.0), "finite"), ((0.1,), r"shape \(2,\)")])
def test_unreachable_or_bad_targets_are_refused(target, words):
    with pytest.raises(UsageError, match=words):
        check_target(target)


def test_target_outside_the_slide_range_is_refused():
    # with a longer forearm the ±0.27 slide range, not the reach, is what binds
    g = dataclasses.replace(reacher_geometry(), r2=(0.3, 0.0))
    assert check_target([0.25, 0.0], g)[0] == 0.25
    with pytest.raises(UsageError, match=r"target_x = 0\.28"):
        check_target([0.28, 0.0], g)


def test_condition_checks_the_elbow_range():
    with pytest.raises(UsageError, match="elbow angle 3.2"):
        ReacherCondition(q0=[0.0, 3.2], target=TARGET)
    c = ReacherCondition(q0=[0.1, 0.2], target=TARGET, qdot0=[0.3, 0.4])
    np.testing.assert_array_equal(c.x0, [0.1, 0.2, 0.3, 0.4])


# -- environment ------------------------------------------------------------------------------
def test_condition_is_set_through_the_simulator():
    cond = ReacherCondition(q0=[0.4, -1.1], target=[-0.05, 0.15], qdot0=[0.2, -0.3])
    env = Reacher([cond], noise=0.0)
    obs, info = env.reset(seed=1, options={"condition": 0})
    assert env.dt == pytest.approx(0.02) and env.sim.frame_skip == 2
    np.testing.assert_array_equal(info["state"], cond.x0)
    np.testing.assert_array_equal(obs, cond.x0)
    np.testing.assert_array_equal(env.data.qpos[2:], [-0.05, 0.15])
    np.testing.assert_array_equal(env.data.qvel[2:], 0.0)
    np.testing.assert_allclose(env.data.body("target").xpos[:2], cond.target, atol=1e-15)
    np.testing.assert_allclose(info["fingertip"], env.data.body("fingertip").xpos[:2], atol=1e-14)
    assert info["condition"] == 0
    for _ in range(5):  # the target stays put
        env.step(np.array([0.5, -0.5]))
    np.testing.assert_allclose(env.data.body("target").xpos[:2], cond.target, atol=1e-15)


def test_reset_options_are_checked():
    env = Reacher([{"q0": [0, 0], "target": TARGET}])
    with pytest.raises(UsageError, match="out of range"):
        env.reset(options={"condition": 1})
    with pytest.raises(UsageError, match="unreachable"):
        env.reset(options={"x0": [0, 0, 0, 0], "target": [0.3, 0.0]})
    with pytest.raises(UsageError, match="go together"):
        env.reset(options={"x0": [0, 0, 0, 0]})
    with pytest.raises(UsageError, match="unknown reset option"):
        env.reset(options={"goal": TARGET})
    with pytest.raises(UsageError, match="noise"):
        Reacher(noise=-1.0)
    # no options: Reacher-v5's own random draw, seeded
    a, b = Reacher(seed=4).reset()[1], Reacher().reset(seed=4)[1]
    np.testing.assert_array_equal(a["state"], b["state"])
    np.testing.assert_array_equal(a["target"], b["target"])


def test_step_counts_clipping_and_reports_both_rewards():
    env = Reacher(noise=0.0, horizon=3)
    _, info = env.reset(options={"x0": [0.2, 0.5, 0.0, 0.0], "target": TARGET})
    x = info["state"]
    for raw, n_clipped in (([1.7, -0.4], 1), ([-2.0, 3.0], 2), ([0.3, 1.0], 0)):
        u = np.clip(raw, -1, 1)
        _, reward, terminated, truncated, info = env.step(np.array(raw))
        assert info["clipped"] == n_clipped
        tip = env.data.body("fingertip").xpos
        dist = np.linalg.norm(tip - env.data.body("target").xpos)
        # Reacher-v5's reward: on the state after the step, with the applied (clipped) torque
        assert info["env_reward"] == pytest.approx(-dist - u @ u, abs=1e-14)
        expected = np.sum((fingertip(x) - TARGET) ** 2) + 1e-3 * u @ u
        assert -reward == pytest.approx(expected, abs=1e-14) and info["cost"] == -reward
        assert not terminated
        x = info["state"]
    assert truncated and env.episode_clipped == 3
    e = fingertip(x) - TARGET
    assert info["final_cost"] == pytest.approx(10 * e @ e + 1e-3 * x[2:] @ x[2:], abs=1e-14)
    # after mj_step, xpos holds the last RK4 stage's kinematics, close to but not at the final qpos
    assert np.linalg.norm(e) == pytest.approx(dist, abs=1e-4)
    for bad in (np.zeros(3), np.array([np.nan, 0.0])):
        with pytest.raises(UsageError, match="action"):
            env.step(bad)


def test_clipped_torque_equals_the_bound():
    env = Reacher(noise=0.0)
    a = env_step(env, [0.2, 0.5, 0.1, 0.0], [5.0, -0.2])
    b = env_step(env, [0.2, 0.5, 0.1, 0.0], [1.0, -0.2])
    np.testing.assert_array_equal(a, b)


def test_elbow_limit_contact_is_recorded():
    env = Reacher(noise=0.0)
    env.reset(options={"x0": [0.0, 2.9, 0.0, 5.0], "target": TARGET})
    flags = [env.step(np.array([0.0, 1.0]))[4]["joint_limit"] for _ in range(5)]
    assert all(flags) and env.episode_limit_steps == 5
    env.reset(options={"x0": [0.0, 0.0, 0.0, 0.0], "target": TARGET})
    assert not env.step(np.array([0.1, 0.1]))[4]["joint_limit"]


def test_measurement_noise_is_seeded_and_has_the_variance():
    env = Reacher([ReacherCondition(q0=[0.1, 0.2], target=TARGET)], noise=1e-2, seed=3)
    errs = []
    for s in range(100):
        obs, info = env.reset(seed=s, options={"condition": 0})
        errs.append(obs - info["state"])
        obs, *_, info = env.step(np.zeros(2))
        errs.append(obs - info["state"])
    errs = np.array(errs)
    np.testing.assert_allclose(errs.var(axis=0), 1e-2, rtol=0.25)
    again = Reacher([ReacherCondition(q0=[0.1, 0.2], target=TARGET)], noise=1e-2)
    np.testing.assert_array_equal(again.reset(seed=99, options={"condition": 0})[0],
                                  env.reset(seed=99, options={"condition": 0})[0])
    init = Reacher(noise=1e-2, noise_mode="initial", seed=0)
    obs, info = init.reset(options={"x0": [0.1, 0.2, 0, 0], "target": TARGET})
    np.testing.assert_array_equal(obs, info["state"])
    assert not np.allclose(info["state"], [0.1, 0.2, 0, 0])


def test_gymnasium_checker_and_registration():
    from gymnasium.utils.env_checker import check_env

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        check_env(Reacher(noise=1e-2), skip_render_check=True)
        env = gym.make("emgps/Reacher-v0", noise=0.0)
    assert isinstance(env.unwrapped, Reacher)


# -- cost -------------------------------------------------------------------------------------
def test_cost_equals_numpy_from_the_fingertip_xpos():
    cost = ReacherCost()
    rng = np.random.default_rng(2)
    X = np.column_stack([rng.uniform(-3, 3, size=(6, 2)), rng.normal(size=(6, 2))])
    U = rng.uniform(-1, 1, size=(6, 2))
    tips = np.array([mujoco_fingertip(x[:2])[0][:2] for x in X])
    e2 = np.sum((tips - TARGET) ** 2, axis=1)
    np.testing.assert_allclose(cost.running(X, U, TARGET), e2 + 1e-3 * np.sum(U**2, axis=1), rtol=0, atol=1e-14)
    np.testing.assert_allclose(cost.final(X, TARGET), 10 * e2 + 1e-3 * np.sum(X[:, 2:] ** 2, axis=1),
                               rtol=0, atol=1e-14)
    assert cost.running(X[0], U[0], TARGET) == pytest.approx(e2[0] + 1e-3 * U[0] @ U[0], abs=1e-14)
    # one CasADi build per set of constants
    assert cost.functions is ReacherCost().functions
    assert cost_functions(1e-3, 10.0, 1e-3, reacher_geometry()) is cost.functions
    assert ReacherCost(rho=1e-2).functions is not cost.functions


@pytest.mark.parametrize("which", ["running", "final"])
def test_expansion_matches_finite_differences(which):
    cost = ReacherCost()
    rng = np.random.default_rng(5)
    ybar = np.concatenate([[0.7, -1.3], rng.normal(size=2), rng.uniform(-1, 1, size=2)])
    if which == "running":
        f = lambda y: cost.running(y[:4], y[4:], TARGET)  # noqa: E731
        expand = lambda y, h: cost.expand_running(y[:4], y[4:], TARGET, hessian=h)  # noqa: E731
    else:
        ybar = ybar[:4]
        f = lambda y: cost.final(y, TARGET)  # noqa: E731
        expand = lambda y, h: cost.expand_final(y, TARGET, hessian=h)  # noqa: E731
    g_fd, H_fd = numerical_gradient_hessian(f, ybar)
    for hessian in ("exact", "gauss-newton"):
        C, c, const = expand(ybar, hessian)
        assert 0.5 * ybar @ C @ ybar + c @ ybar + const == pytest.approx(f(ybar), abs=1e-13)
        np.testing.assert_allclose(C @ ybar + c, g_fd, rtol=0, atol=1e-9)  # both have the exact gradient
        np.testing.assert_array_equal(C, C.T)
    C, *_ = expand(ybar, "exact")
    np.testing.assert_allclose(C, H_fd, rtol=0, atol=1e-6)
    C_gn, *_ = expand(ybar, "gauss-newton")
    assert np.linalg.eigvalsh(C_gn).min() > -1e-14
    assert not np.allclose(C_gn, C, atol=1e-6)  # away from the target the residual term shows


def test_gauss_newton_is_exact_where_the_residual_vanishes():
    cost = ReacherCost()
    x = np.array([0.9, 1.4, 0.3, -0.2])
    t = fingertip(x)
    u = np.array([0.4, -0.7])
    C_gn, c_gn, k_gn = cost.expand_running(x, u, t)
    C_ex, c_ex, k_ex = cost.expand_running(x, u, t, hessian="exact")
    np.testing.assert_allclose(C_gn, C_ex, rtol=0, atol=1e-14)
    np.testing.assert_allclose(c_gn, c_ex, rtol=0, atol=1e-14)
    F_gn, F_ex = cost.expand_final(x, t), cost.expand_final(x, t, hessian="exact")
    for a, b in zip(F_gn, F_ex):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-13)


def test_batched_expansion_and_bad_input():
    cost = ReacherCost()
    rng = np.random.default_rng(1)
    X, U = rng.normal(size=(4, 4)), rng.uniform(-1, 1, size=(4, 2))
    C, c, const = cost.expand_running(X, U, TARGET)
    assert C.shape == (4, 6, 6) and c.shape == (4, 6) and const.shape == (4,)
    C2, c2, k2 = cost.expand_running(X[2], U[2], TARGET)
    np.testing.assert_array_equal(C[2], C2)
    np.testing.assert_array_equal(c[2], c2)
    assert const[2] == k2
    with pytest.raises(UsageError, match="hessian"):
        cost.expand_running(X[0], U[0], TARGET, hessian="bfgs")
    with pytest.raises(UsageError, match="shape"):
        cost.running(np.zeros(3), np.zeros(2), TARGET)
    with pytest.raises(UsageError, match="NaN"):
        cost.final([0, np.nan, 0, 0], TARGET)
    with pytest.raises(UsageError, match="rho"):
        ReacherCost(rho=0.0)


# -- the simulator's derivatives --------------------------------------------------------------
def test_linearisation_matches_differences_of_env_step(nominal):
    X, U = nominal
    deriv = SimulatorDerivatives()
    A, B, c = deriv.linearize(X, U, TARGET)
    env = Reacher(noise=0.0)
    h = 1e-4  # the step is nearly affine over it: these differences agree to ~1e-11 with h = 3e-4
    worst = 0.0
    for k in range(0, len(U), 3):
        A_fd, B_fd = np.zeros((4, 4)), np.zeros((4, 2))
        for i in range(4):
            e = np.eye(4)[i] * h
            A_fd[:, i] = (env_step(env, X[k] + e, U[k]) - env_step(env, X[k] - e, U[k])) / (2 * h)
        for j in range(2):
            e = np.eye(2)[j] * h
            B_fd[:, j] = (env_step(env, X[k], U[k] + e) - env_step(env, X[k], U[k] - e)) / (2 * h)
        worst = max(worst, abs(A[k] - A_fd).max(), abs(B[k] - B_fd).max())
        # exact at the nominal point
        np.testing.assert_allclose(A[k] @ X[k] + B[k] @ U[k] + c[k], X[k + 1], rtol=0, atol=1e-12)
    assert worst < 1e-8, worst


def test_linearisation_is_second_order_accurate(nominal):
    X, U = nominal
    A, B, c = SimulatorDerivatives().linearize(X[:-1], U, TARGET)
    env = Reacher(noise=0.0)
    rng = np.random.default_rng(0)
    dx, du = rng.normal(size=4), rng.normal(size=2)
    for k in (2, 7):
        errs = []
        for s in (1e-2, 5e-3, 2.5e-3):
            x, u = X[k] + s * dx, U[k] + s * du
            errs.append(np.abs(env_step(env, x, u) - (A[k] @ x + B[k] @ u + c[k])).max())
        ratios = np.array(errs[:-1]) / np.array(errs[1:])
        assert np.all((ratios > 3.5) & (ratios < 4.5)), (errs, ratios)


def test_no_halved_torque_at_the_bound():
    x = np.array([0.3, 0.8, 0.5, -1.0])
    deriv = SimulatorDerivatives()
    env = Reacher(noise=0.0)
    _, B_bound, c_bound = deriv.linearize(x[None], np.array([[1.0, -1.0]]), TARGET)
    h = 1e-6  # one-sided differences from inside the box
    B_in = np.column_stack([
        (env_step(env, x, [1.0, -1.0]) - env_step(env, x, [1.0 - h, -1.0])) / h,
        (env_step(env, x, [1.0, -1.0 + h]) - env_step(env, x, [1.0, -1.0])) / h,
    ])
    np.testing.assert_allclose(B_bound[0], B_in, rtol=0, atol=1e-6)
    assert B_bound[0][2, 0] > 3.0  # ≈ gear·dt / (armature + link inertia): about 4 rad/s per unit torque
    # beyond the bound the environment clips; the model stays exact at the given nominal action
    _, B_out, c_out = deriv.linearize(x[None], np.array([[1.5, -1.0]]), TARGET)
    np.testing.assert_allclose(B_out, B_bound, atol=1e-12)
    np.testing.assert_allclose(B_out[0] @ [1.5, -1.0] + c_out[0], B_bound[0] @ [1.0, -1.0] + c_bound[0], atol=1e-13)
    np.testing.assert_allclose(deriv.step(x, [1.5, -1.0], TARGET), env_step(env, x, [1.5, -1.0]), atol=1e-14)


def test_linearisation_refuses_bad_input(nominal):
    X, U = nominal
    deriv = SimulatorDerivatives()
    with pytest.raises(UsageError, match="states must have shape"):
        deriv.linearize(X[:5], U, TARGET)
    with pytest.raises(UsageError, match="actions must have shape"):
        deriv.linearize(X, U[:, :1], TARGET)
    with pytest.raises(UsageError, match="finite"):
        deriv.linearize(np.where(X == X[3, 1], np.nan, X), U, TARGET)
    with pytest.raises(UsageError, match="unreachable"):
        deriv.linearize(X, U, [0.25, 0.0])
