"""A gymnasium environment behind the task protocol: MeasuredEnv and GymnasiumSystem on InvertedPendulum-v5.

The facts compared against are the simulator's own (MuJoCo's qpos/qvel, a second plain
InvertedPendulum-v5 stepped with the same actions, its |θ| > 0.2 termination rule) and costs
written out with NumPy.
"""

import dataclasses
import subprocess
import sys
import warnings

import gymnasium as gym
import numpy as np
import pytest

from emgps_casadi import UsageError
from emgps_casadi.config import Condition, NoiseConfig, Task
from emgps_casadi.controllers import LinearGaussianController
from emgps_casadi.costs import QuadraticCost
from emgps_casadi.rollouts import Trajectories, sample_rollouts
from emgps_casadi.tasks import (GymnasiumSystem, MeasuredEnv, StateSuccessTest, mujoco_get_state, mujoco_set_state,
                                register_system, system_of)

ENV_ID = "InvertedPendulum-v5"
WEIGHTS = np.array([0.1, 10.0, 0.01, 0.01])
"""The state weights of the pendulum cost: x, θ, ẋ, θ̇."""


def quadratic_cost(c=0):
    return QuadraticCost(np.diag(WEIGHTS), np.array([[1e-3]]), np.zeros(4), np.zeros(1))


def numpy_costs(states, actions):
    """ℓ_k = Σ w_i x_i² + 1e-3 u², written out (no final term) [..., K]."""
    return np.sum(WEIGHTS * states[..., :-1, :] ** 2, axis=-1) + 1e-3 * actions[..., 0] ** 2


def pendulum(conditions=((0.0, 0.1, 0.0, 0.0),), **kw):
    kw = {"horizon": 50, "cost_of": quadratic_cost, **kw}
    return MeasuredEnv(gym.make(ENV_ID), list(conditions), **kw)


def test_the_state_is_the_simulators_after_set_state_and_each_step():
    env = pendulum(noise=1e-3, seed=0)
    x0 = np.array([0.3, -0.05, 0.2, 0.4])
    obs, info = env.reset(seed=1, options={"x0": x0})
    data = env.env.unwrapped.data
    np.testing.assert_array_equal(info["state"], x0)
    np.testing.assert_array_equal(np.concatenate([data.qpos, data.qvel]), x0)
    assert not np.allclose(obs, x0)  # measured with noise
    for u in (0.5, -1.0, 2.0):
        obs, _, _, _, info = env.step(np.array([u]))
        np.testing.assert_array_equal(info["state"], np.concatenate([data.qpos, data.qvel]))
        np.testing.assert_array_equal(env.state, info["state"])


def test_the_dynamics_and_reward_are_the_wrapped_envs_own():
    """A plain InvertedPendulum-v5 set to the same start and given the same actions: same states, same rewards."""
    env = pendulum(horizon=30)
    plain = gym.make(ENV_ID).unwrapped
    plain.reset(seed=0)
    _, info = env.reset(seed=0, options={"condition": 0})
    plain.set_state(info["state"][:2], info["state"][2:])
    rng = np.random.default_rng(0)
    for k in range(30):
        u = rng.uniform(-2, 2, size=1)
        _, reward, terminated, truncated, info = env.step(u)
        obs_plain, reward_plain, term_plain, _, _ = plain.step(u)
        np.testing.assert_allclose(info["state"], obs_plain, rtol=0, atol=1e-12)
        assert info["env_reward"] == reward_plain and info["env_terminated"] == term_plain
        assert not terminated and truncated == (k == 29)


def test_no_early_termination_and_info_says_the_wrapped_env_would_have():
    """Unactuated from θ = 0.15 the pole falls: InvertedPendulum-v5 terminates once |θ| > 0.2."""
    env = pendulum(conditions=[(0.0, 0.15, 0.0, 0.0)], horizon=40)
    env.reset(seed=0, options={"condition": 0})
    thetas, flags, firsts = [], [], []
    for k in range(40):
        _, _, terminated, truncated, info = env.step(np.zeros(1))
        assert not terminated and truncated == (k == 39)
        thetas.append(info["state"][1])
        flags.append(info["env_terminated"])
        firsts.append(info["env_terminated_at"])
    fell = np.abs(thetas) > 0.2
    assert fell[-1] and not fell[0]
    np.testing.assert_array_equal(flags, fell)
    first = int(np.argmax(fell)) + 1
    assert firsts[-1] == first == env.env_terminated_at and firsts[first - 2] is None
    assert info["env_reward"] == 0.0  # a fallen pole earns nothing
    env.reset(seed=0, options={"condition": 0})
    assert env.env_terminated_at is None


def test_measurement_noise_has_the_variance_and_replays_with_its_seed():
    var = 0.01
    env = pendulum(noise=var, horizon=500)

    def errors(seed):
        obs, info = env.reset(seed=seed, options={"condition": 0})
        out = [obs - info["state"]]
        for _ in range(499):
            obs, _, _, _, info = env.step(np.zeros(1))
            out.append(obs - info["state"])
        return np.array(out)

    e = errors(3)
    # 2000 draws: the sample variance has a relative s.e. of sqrt(2/2000) ≈ 3 %
    assert e.var() == pytest.approx(var, rel=0.12)
    np.testing.assert_allclose(e.mean(axis=0), 0.0, atol=4 * np.sqrt(var / 500))
    np.testing.assert_allclose(np.var(e, axis=0), var, rtol=0.25)
    np.testing.assert_array_equal(errors(3), e)
    assert not np.allclose(errors(4), e)


def test_initial_noise_mode_perturbs_the_start_and_measures_exactly():
    var = 0.04
    env = pendulum(conditions=[(0.0, 0.0, 0.0, 0.0)], noise=var, noise_mode="initial", horizon=2)
    starts = []
    for s in range(400):
        obs, info = env.reset(seed=s, options={"condition": 0})
        np.testing.assert_array_equal(obs, info["state"])
        starts.append(info["state"])
    assert np.var(starts) == pytest.approx(var, rel=0.15)


def test_a_condition_draws_its_start_from_its_covariance():
    cov = np.diag([0.01, 0.0, 0.0, 0.0])
    cond = Condition(mean=(0.1, 0.0, 0.0, 0.0), cov=tuple(map(tuple, cov)))
    env = pendulum(conditions=[cond], horizon=2)
    x = np.array([env.reset(seed=s, options={"condition": 0})[1]["state"] for s in range(400)])
    assert x[:, 0].mean() == pytest.approx(0.1, abs=4 * 0.1 / 20) and x[:, 0].var() == pytest.approx(0.01, rel=0.2)
    np.testing.assert_array_equal(x[:, 1:], 0.0)


def test_the_reward_is_minus_the_tasks_cost_with_the_final_term_at_the_last_step():
    ca = pytest.importorskip("casadi")
    from emgps_casadi.casadi_cost import CasadiCost

    xs, us = ca.SX.sym("x", 4), ca.SX.sym("u", 1)
    running = ca.Function("r", [xs, us], [ca.dot(ca.DM(WEIGHTS), xs**2) + 1e-3 * us[0] ** 2])
    final = ca.Function("f", [xs], [5.0 * xs[1] ** 2 + xs[2] ** 2])
    built = []
    env = pendulum(horizon=6, cost_of=lambda c: built.append(c) or CasadiCost(running, final))
    _, info = env.reset(seed=0, options={"condition": 0})
    X, U, rewards = [info["state"]], [], []
    for u in (0.5, 4.0, -1.0, 0.0, 1.0, -2.5):
        _, r, _, _, info = env.step(np.array([u]))
        X.append(info["state"])
        U.append([np.clip(u, -3, 3)])  # the cost sees the applied action
        rewards.append(r)
        assert info["clipped"] == int(abs(u) > 3)
    X, U = np.array(X), np.array(U)
    expected = numpy_costs(X, U)
    expected[-1] += 5.0 * X[-1, 1] ** 2 + X[-1, 2] ** 2
    np.testing.assert_allclose(-np.array(rewards), expected, rtol=1e-12)
    assert built == [0]  # one cost per condition, however many steps


def test_sample_rollouts_records_the_true_states_clipped_actions_and_costs():
    env = pendulum(conditions=[(0.0, 0.1, 0.0, 0.0), (0.0, -0.1, 0.0, 0.0)], noise=1e-3, horizon=20)
    ctl = LinearGaussianController.constant(20, 4, 1, variance=4.0, F=[[0.0, 5.0, 0.0, 0.5]])
    traj = sample_rollouts(env, ctl, [0, 1], 3, seed=7)
    assert traj.states.shape == (6, 21, 4) and traj.actions.shape == (6, 20, 1)
    np.testing.assert_array_equal(traj.condition, [0, 0, 0, 1, 1, 1])
    np.testing.assert_array_equal(traj.states[:, 0, 1], [0.1] * 3 + [-0.1] * 3)
    assert np.any(np.abs(traj.actions) > 3) and np.all(np.abs(traj.applied) <= 3)
    np.testing.assert_allclose(traj.costs, numpy_costs(traj.states, traj.applied), rtol=1e-12)
    noise = traj.observations - traj.states
    assert 0.3e-3 < noise.var() < 3e-3
    # the recorded states are the simulator's: replay rollout 0's applied actions on a plain env
    plain = gym.make(ENV_ID).unwrapped
    plain.reset(seed=0)
    plain.set_state(traj.states[0, 0, :2], traj.states[0, 0, 2:])
    for k in range(20):
        obs, *_ = plain.step(traj.applied[0, k])
        np.testing.assert_allclose(obs, traj.states[0, k + 1], atol=1e-12)
    again = sample_rollouts(env, ctl, [0, 1], 3, seed=7)
    np.testing.assert_array_equal(again.observations, traj.observations)


def test_the_gymnasium_checker_accepts_it():
    from gymnasium.utils.env_checker import check_env

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        check_env(pendulum(noise=1e-3), skip_render_check=True)


@pytest.mark.parametrize("kwargs, message", [
    ({"noise": -1.0}, "noise: must be a non-negative number, got -1.0"),
    ({"noise_mode": "sometimes"}, "noise_mode: unknown value 'sometimes'"),
    ({"horizon": 0}, "horizon: must be a positive integer, got 0"),
    ({"conditions": []}, "conditions: expected a non-empty list"),
    ({"conditions": [(0.0, 0.1, 0.0, 0.0), (0.0, 0.1)]}, r"conditions\[1\]: 2 state entries, conditions\[0\] has 4"),
    ({"conditions": [(0.0, 0.1, 0.0)]}, r"get_state: returned shape \(4,\), expected \(3,\)"),
    ({"conditions": [Condition(mean=(0, 0, 0, 0), cov=((1, 0), (0, 1)))]},
     r"conditions\[0\]\.cov: must have shape \(4, 4\)"),
    ({"conditions": [Condition(mean=(0, 0, 0, 0), cov=tuple(map(tuple, -np.eye(4))))]},
     r"conditions\[0\]\.cov: must be positive semidefinite"),
    ({"cost_of": None}, "cost_of: expected a function"),
])
def test_bad_construction_is_named(kwargs, message):
    with pytest.raises(UsageError, match=message):
        pendulum(**kwargs)


def test_bad_resets_and_steps_are_named():
    env = pendulum()
    with pytest.raises(UsageError, match="step: call reset first"):
        env.step(np.zeros(1))
    with pytest.raises(UsageError, match=r"unknown reset option\(s\) \['target'\]; use 'condition' or 'x0'"):
        env.reset(options={"target": 1})
    with pytest.raises(UsageError, match="condition 1 out of range: the environment has 1 conditions"):
        env.reset(options={"condition": 1})
    with pytest.raises(UsageError, match="condition -1 out of range"):
        env.reset(options={"condition": -1})
    with pytest.raises(UsageError, match=r"x0: must have shape \(4,\), got \(3,\)"):
        env.reset(options={"x0": [0.0, 0.1, 0.0]})
    with pytest.raises(UsageError, match=r"condition 2 out of range"):
        env.condition_cost(2)
    env.reset(options={"condition": 0})
    with pytest.raises(UsageError, match=r"action: must have shape \(1,\), got \(2,\)"):
        env.step(np.zeros(2))
    with pytest.raises(UsageError, match="action: must be finite"):
        env.step(np.array([np.nan]))
    with pytest.raises(UsageError, match=r"mujoco_set_state: expected nq \+ nv = 4 numbers \[qpos, qvel\], got shape"):
        mujoco_set_state(env.env, np.zeros(5))
    # a start outside the conditions is costed by condition 0's cost
    env.reset(options={"x0": [0.0, 0.1, 0.0, 0.0]})
    assert env.step(np.zeros(1))[1] == pytest.approx(-10.0 * 0.1**2)


def test_a_non_mujoco_env_needs_its_own_state_functions():
    with pytest.raises(UsageError, match="mujoco_get_state: PendulumEnv has no MuJoCo data"):
        MeasuredEnv(gym.make("Pendulum-v1"), [(0.0, 0.0)], horizon=5, cost_of=quadratic_cost)
    # the classic pendulum's state is (θ, θ̇) in env.unwrapped.state
    env = MeasuredEnv(gym.make("Pendulum-v1"), [(np.pi, 0.0)], horizon=5, cost_of=quadratic_cost,
                      get_state=lambda e: np.array(e.unwrapped.state, dtype=float),
                      set_state=lambda e, x: setattr(e.unwrapped, "state", np.array(x)))
    _, info = env.reset(seed=0, options={"condition": 0})
    np.testing.assert_array_equal(info["state"], [np.pi, 0.0])
    assert env.nu == 1


def test_the_state_success_test_on_hand_built_rollouts():
    K = 5
    states = np.zeros((4, K + 1, 4))
    states[:, K - 1, 1] = [0.0, 0.049, -0.051, 0.01]  # the tested state x_K (0-based K-1)
    states[:, K, 1] = 1.0  # the state after the last action is not tested
    states[3, 2, 1] = 0.25  # the pole fell in between
    traj = Trajectories(states, states.copy(), np.zeros((4, K, 1)), np.zeros((4, K)), np.ones((4, K)), np.zeros(4, int))
    np.testing.assert_array_equal(StateSuccessTest(1, 0.0, 0.05).passes(traj), [True, True, False, True])
    np.testing.assert_array_equal(StateSuccessTest(1, 0.0, 0.05, always_within=0.2).passes(traj),
                                  [True, True, False, False])
    np.testing.assert_allclose(StateSuccessTest(1, 0.0, 0.05).distance(traj), [0.0, 0.049, 0.051, 0.01])
    np.testing.assert_allclose(StateSuccessTest([0, 1], [0.0, 0.01], 1.0).distance(traj)[:2], [0.01, 0.039])
    with pytest.raises(UsageError, match=r"index: \[7\] out of range for states of 4 entries"):
        StateSuccessTest(7, 0.0, 0.05).passes(traj)
    with pytest.raises(UsageError, match="radius: must be a positive number"):
        StateSuccessTest(1, 0.0, -1.0)
    with pytest.raises(UsageError, match="target: expected 2 finite numbers"):
        StateSuccessTest([0, 1], [0.0, 1.0, 2.0], 1.0)


@register_system
class TiltedPendulum(GymnasiumSystem):
    """The test suite's InvertedPendulum-v5 system (a NumPy cost, the default zero-mean drift)."""

    name, nx, nu = "test-inverted-pendulum", 4, 1

    def make_wrapped(self):
        return gym.make(ENV_ID)

    def cost(self, condition):
        return quadratic_cost(condition)

    def success_test(self):
        return StateSuccessTest(1, 0.0, 0.05, always_within=0.2)


def pendulum_task(**kw):
    cov = tuple(map(tuple, np.zeros((4, 4))))
    return Task(name="pendulum", system="test-inverted-pendulum", horizon=10, physics=None, cost=None,
                noise=NoiseConfig(variance=1e-3), conditions=(Condition(mean=(0.0, 0.1, 0.0, 0.0), cov=cov),), **kw)


def test_a_gymnasium_system_runs_through_the_protocol():
    task = pendulum_task()
    system = system_of(task)
    assert isinstance(system, TiltedPendulum) and (task.nx, task.nu) == (4, 1)
    env = system.make_env()
    assert env.unwrapped.task is task and env.horizon == 10 and env.noise == 1e-3
    ctl = system.initial_controller("drift", 0.1)
    np.testing.assert_array_equal(ctl.F, 0.0)
    np.testing.assert_array_equal(ctl.e, 0.0)
    traj = sample_rollouts(env, ctl, [0], 4, seed=0)
    assert traj.states.shape == (4, 11, 4)
    np.testing.assert_allclose(traj.costs, numpy_costs(traj.states, traj.applied), rtol=1e-12)
    # the zero-mean start lets the pole drift: the test looks at θ at x_K
    np.testing.assert_allclose(system.success_test().distance(traj), np.abs(traj.states[:, 9, 1]))
    np.testing.assert_array_equal(mujoco_get_state(env.env), traj.states[-1, -1])


def test_a_system_whose_dimensions_differ_from_its_env_is_named():
    class Wrong(GymnasiumSystem):
        name, nx, nu = "test-wrong-pendulum", 4, 2
        make_wrapped, cost, success_test = TiltedPendulum.make_wrapped, TiltedPendulum.cost, TiltedPendulum.success_test

    register_system(Wrong)
    task = dataclasses.replace(pendulum_task(), system="test-wrong-pendulum")
    with pytest.raises(UsageError, match=r"Wrong: \(nx, nu\) = \(4, 2\), its environment's states and actions \(4, 1\)"):
        system_of(task).make_env()


def test_importing_the_tasks_imports_neither_casadi_nor_mujoco_nor_torch():
    code = ("import sys, emgps_casadi.tasks\n"
            "from emgps_casadi.tasks import GymnasiumSystem, MeasuredEnv\n"
            "print([m for m in ('casadi', 'mujoco', 'torch') if m in sys.modules])")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"
