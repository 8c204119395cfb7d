"""The task protocol (SPEC §12): every task file in models/ through it, and a system of one's own."""

from pathlib import Path

import numpy as np
import pytest

from finite_differences import numerical_gradient_hessian

from emgps_casadi import UsageError
from emgps_casadi.config import Task, load_task
from emgps_casadi.controllers import LinearGaussianController
from emgps_casadi.rollouts import Trajectories, sample_rollouts
from emgps_casadi.tasks import INITIAL_CONTROLLERS, PointMassSystem, System, register_system, system_of

MODELS = sorted((Path(__file__).resolve().parents[1] / "models").glob("*.toml"))


@pytest.mark.parametrize("path", MODELS, ids=lambda p: p.stem)
def test_every_task_file_runs_through_the_protocol(path):
    task = load_task(path)
    system = system_of(task)
    env = system.make_env()
    obs, _ = env.reset(seed=0, options={"condition": 0})
    assert obs.shape == (system.nx,) and env.action_space.shape == (system.nu,)
    for kind in INITIAL_CONTROLLERS:
        if kind == "lqr" and system.exact_linear_model() is None:
            with pytest.raises(UsageError, match="no exact linear model"):
                system.initial_controller(kind, 0.1)
            continue
        ctl = system.initial_controller(kind, 0.1)
        assert (ctl.K, ctl.nx, ctl.nu) == (system.horizon, system.nx, system.nu)
        np.testing.assert_allclose(ctl.cov, np.broadcast_to(0.1 * np.eye(system.nu), ctl.cov.shape))
    model = system.exact_linear_model()
    if model is not None:
        # the exact model is the environment's physics: one step from a given state, no noise
        A, B, c = model
        x0, u = np.array([1.0, 6.0, 0.5, -0.2]), np.array([3.0, -2.0])
        env.reset(seed=0, options={"x0": x0})
        np.testing.assert_allclose(env.step(u)[4]["state"], A @ x0 + B @ u + c, atol=1e-9)


def hand_built(task: Task, final_positions, tested_actions) -> Trajectories:
    """Rollouts whose tested state x_K and action u_{K-1} (SPEC §10's indices) are the given ones."""
    N, K = len(final_positions), task.horizon
    states = np.zeros((N, K + 1, 4))
    actions = np.zeros((N, K, 2))
    states[:, K - 1, :2] = final_positions
    actions[:, K - 2] = tested_actions
    states[:, K, :2] = 100.0  # the state after the last action is not tested
    actions[:, K - 1] = 100.0  # nor is the last action
    return Trajectories(states, states.copy(), actions, np.zeros((N, K)), np.ones((N, K)), np.zeros(N, int))


def test_the_point_mass_success_test_on_hand_built_cases():
    task = Task()
    test = system_of(task).success_test()
    target = np.array(task.cost.x_target[:2])
    traj = hand_built(task,
                      [target, target + [0.79, 0], target + [0, 1.99], target + [0.81, 0], target, target],
                      [[0, 0], [0, 0], [0, 0], [0, 0], [0.39, 0], [0, 1.51]])
    np.testing.assert_array_equal(test.passes(traj), [True, True, True, False, True, False])
    np.testing.assert_allclose(test.distance(traj), [0, 0.79, 1.99, 0.81, 0, 0], atol=1e-12)


def test_an_unknown_system_is_named():
    with pytest.raises(UsageError, match="system: unknown system 'cartpole'"):
        system_of(Task().replace(system="cartpole"))
    with pytest.raises(UsageError, match="system: expected the name of a system"):
        Task().replace(system=3)
    with pytest.raises(UsageError, match="initial controller: unknown option 'pd'"):
        system_of(Task()).initial_controller("pd", 1.0)


def test_a_system_of_ones_own_drives_the_loops_through_the_protocol():
    """A registered system changes what the loops sample: here the point mass with a doubled action."""

    class DoubledPointMass(PointMassSystem):
        name = "doubled-pointmass"

        def make_env(self):
            env = super().make_env()
            step = env.step
            env.step = lambda u: step(2.0 * np.asarray(u))
            return env

    register_system(DoubledPointMass)
    task = Task().replace(system="doubled-pointmass", noise__variance=0.0, horizon=5)
    system = system_of(task)
    assert isinstance(system, DoubledPointMass) and isinstance(system, System)
    ctl = LinearGaussianController.constant(5, 4, 2, e=np.array([1.0, 1.0]), variance=1e-12)
    traj = sample_rollouts(system.make_env(), ctl, [0], 1, seed=0)
    plain = sample_rollouts(PointMassSystem(task).make_env(), ctl, [0], 1, seed=0)
    dt_damp = task.physics.dt * (1 - task.physics.damping * task.physics.dt)
    # velocity actuation: each step moves the position by dt·(1 − c·dt)·(u + g·dt), u doubled
    np.testing.assert_allclose(traj.states[0, -1, 0] - plain.states[0, -1, 0], 5 * dt_damp * 1.0, rtol=1e-6)
    with pytest.raises(UsageError, match="expected a System subclass"):
        register_system(object)


def _exact_hessian_task(task: Task) -> Task:
    return task.replace(cost__hessian="exact") if hasattr(task.cost, "hessian") else task


@pytest.mark.parametrize("path", MODELS, ids=lambda p: p.stem)
def test_every_task_cost_expansion_matches_finite_differences(path):
    """The expansion the learners use (SPEC §12): value and gradient of ℓ at the point, the exact Hessian's."""
    rng = np.random.default_rng(0)
    task = load_task(path)
    nx, nu, K = task.nx, task.nu, 3
    for c in range(len(task.conditions)):
        for t in (task, _exact_hessian_task(task)):
            cost = system_of(t).cost(c)
            X, U = rng.normal(size=(K + 1, nx)), rng.normal(size=(K, nu))
            running, final = cost.expand(X, U)

            def step(y, k=1):
                Xs, Us = X.copy(), U.copy()
                Xs[k], Us[k] = y[:nx], y[nx:]
                return float(cost.stage_costs(Xs, Us)[k])

            y = np.concatenate([X[1], U[1]])
            g, H = numerical_gradient_hessian(step, y)
            assert 0.5 * y @ running.C[1] @ y + running.c[1] @ y + running.const[1] == pytest.approx(step(y), rel=1e-9)
            np.testing.assert_allclose(running.C[1] @ y + running.c[1], g, rtol=1e-6, atol=1e-7)
            if t is not task or not hasattr(task.cost, "hessian"):
                np.testing.assert_allclose(running.C[1], H, rtol=1e-4, atol=1e-5)
            if final is not None:
                def last(x):
                    Xs = X.copy()
                    Xs[-1] = x
                    return float(cost.stage_costs(Xs, U)[-1] - cost.stage_costs(X, U)[-1])

                gK, _ = numerical_gradient_hessian(last, X[-1])
                np.testing.assert_allclose(final[0] @ X[-1] + final[1], gK, rtol=1e-6, atol=1e-7)


def test_the_reacher_success_test_on_hand_built_cases():
    from emgps_casadi.envs.reacher import reacher_geometry
    from emgps_casadi.evaluation.reacher_yardsticks import inverse_kinematics

    task = load_task(Path(MODELS[0]).parent / "reacher.toml")
    system = system_of(task)
    test = system.success_test()
    K = task.horizon
    g = reacher_geometry()
    # per condition: the fingertip on its target, 0.019 m and 0.021 m off it along x, and a large torque
    rows, conds, torques, offsets = [], [], [], []
    for c, cond in enumerate(task.conditions):
        for dx, u in ((0.0, 0.0), (0.019, 0.0), (0.021, 0.0), (0.0, 0.21)):
            q = inverse_kinematics(np.array(cond.target) + [dx, 0.0], g)[0]
            rows.append(q)
            conds.append(c)
            torques.append(u)
            offsets.append(dx)
    N = len(rows)
    states = np.zeros((N, K + 1, 4))
    states[:, K - 1, :2] = rows
    states[:, K, :2] = 3.0  # the state after the last action is not tested
    actions = np.zeros((N, K, 2))
    actions[:, K - 2, 0] = torques
    actions[:, K - 1] = 5.0  # nor is the last action, which the environment clips to 1 anyway
    traj = Trajectories(states, states.copy(), actions, np.zeros((N, K)), np.ones((N, K)), np.array(conds),
                        applied=np.clip(actions, -1, 1))
    np.testing.assert_array_equal(test.passes(traj), [True, True, False, False] * len(task.conditions))
    np.testing.assert_allclose(test.distance(traj), offsets, atol=1e-9)
    # judged against its own condition's target: the same states under the other condition fail
    swapped = Trajectories(states, states.copy(), actions, np.zeros((N, K)), np.ones((N, K)), 1 - np.array(conds),
                           applied=np.clip(actions, -1, 1))
    assert not test.passes(swapped).any()
