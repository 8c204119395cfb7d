"""sample_rollouts: shapes, seeding, costs on true states, any callable policy."""

import math

import numpy as np
import pytest

from emgps_casadi import LinearGaussianController, Trajectories, sample_rollouts
from emgps_casadi.envs import PointMass


def test_shapes_and_condition_index():
    env = PointMass()
    ctl = LinearGaussianController.constant(env.horizon, 4, 2, variance=0.5)
    tr = sample_rollouts(env, ctl, [0, 1], 3, seed=0)
    assert tr.states.shape == (6, 31, 4) and tr.observations.shape == (6, 31, 4)
    assert tr.actions.shape == (6, 30, 2) and tr.costs.shape == (6, 30) and tr.observed_costs.shape == (6, 30)
    np.testing.assert_array_equal(tr.condition, [0, 0, 0, 1, 1, 1])
    # The costs by hand, as explicit sums over the task's cost settings, on the true states.
    cfg = env.task.cost
    for n in range(6):
        for k in range(30):
            x, u = tr.states[n, k], tr.actions[n, k]
            Y = sum((x[i] - cfg.x_target[i]) * cfg.Qx[i][j] * (x[j] - cfg.x_target[j]) for i in range(4) for j in range(4))
            Y += sum((u[i] - cfg.u_target[i]) * cfg.Qu[i][j] * (u[j] - cfg.u_target[j]) for i in range(2) for j in range(2))
            assert tr.costs[n, k] == pytest.approx(Y, rel=1e-12, abs=1e-12), (n, k)
            assert tr.observed_costs[n, k] == pytest.approx(math.exp(-Y), rel=1e-12, abs=1e-300), (n, k)
    # ... and for the point mass: Y = (px - 5)² + (py - 20)² + 5e-5·|u|² (SPEC §1).
    px, py = tr.states[:, :-1, 0], tr.states[:, :-1, 1]
    np.testing.assert_allclose(tr.costs, (px - 5.0) ** 2 + (py - 20.0) ** 2 + 5e-5 * (tr.actions ** 2).sum(-1), rtol=1e-12)
    # The environment's own step outputs agree: replaying the actions from the recorded start gives
    # the same true states and a reward of -Y_k (the costs are not those of the measurements).
    replay = PointMass()
    for n in range(6):
        replay.reset(seed=0, options={"x0": tr.states[n, 0]})
        for k in range(30):
            _, reward, _, _, info = replay.step(tr.actions[n, k])
            assert info["state"] == pytest.approx(tr.states[n, k + 1], rel=1e-12, abs=1e-12)
            assert -reward == pytest.approx(tr.costs[n, k], rel=1e-12, abs=1e-12) and info["cost"] == -reward
    assert np.abs(env.cost.value(tr.observations[:, :-1], tr.actions) - tr.costs).max() > 1e-3


def test_seeding():
    env = PointMass()
    ctl = LinearGaussianController.constant(env.horizon, 4, 2, variance=0.5)
    a = sample_rollouts(env, ctl, 2, 2, seed=11)
    b = sample_rollouts(env, ctl, 2, 2, seed=11)
    c = sample_rollouts(env, ctl, 2, 2, seed=12)
    np.testing.assert_array_equal(a.observations, b.observations)
    np.testing.assert_array_equal(a.actions, b.actions)
    assert not np.array_equal(a.actions, c.actions)


def test_policy_sees_only_the_measurement():
    env = PointMass(noise=0.3)
    seen = []

    def policy(k, obs, rng):
        seen.append(obs.copy())
        return np.zeros(2)

    tr = sample_rollouts(env, policy, [0], 1, seed=0)
    np.testing.assert_array_equal(np.array(seen), tr.observations[0, :-1])
    assert np.abs(tr.observations - tr.states).max() > 0.1


def test_true_states_follow_the_physics_under_feedback():
    from emgps_casadi.envs import exact_linear_dynamics

    env = PointMass()
    A, B, c = exact_linear_dynamics(env.task)
    ctl = LinearGaussianController.constant(env.horizon, 4, 2, variance=0.5, F=-np.eye(2, 4))
    tr = sample_rollouts(env, ctl, [0], 2, seed=0)
    pred = tr.states[:, :-1] @ A.T + tr.actions @ B.T + c
    np.testing.assert_allclose(tr.states[:, 1:], pred, atol=1e-9)


def test_save_load_select_concatenate(tmp_path):
    env = PointMass()
    ctl = LinearGaussianController.constant(env.horizon, 4, 2, variance=0.5)
    tr = sample_rollouts(env, ctl, [0, 1], 2, seed=0)
    tr.save(tmp_path / "r.npz")
    back = Trajectories.load(tmp_path / "r.npz")
    np.testing.assert_array_equal(back.actions, tr.actions)
    both = Trajectories.concatenate([tr.select(tr.condition == 0), tr.select(tr.condition == 1)])
    np.testing.assert_array_equal(both.states, tr.states)


def test_errors():
    env = PointMass()
    with pytest.raises(ValueError, match="n_per_condition"):
        sample_rollouts(env, lambda k, x, r: np.zeros(2), [0], 0)
    with pytest.raises(FloatingPointError, match="non-finite action at step 0"):
        sample_rollouts(env, lambda k, x, r: np.full(2, np.nan), [0], 1)


def test_an_environment_that_terminates_early_is_refused_by_name():
    from emgps_casadi import PointMass, UsageError
    from emgps_casadi.controllers import LinearGaussianController

    env = PointMass()
    step = env.step

    def terminating(u):
        obs, r, _, truncated, info = step(u)
        return obs, r, info["step"] == 3, truncated, info

    env.step = terminating  # replaced on the instance: the rollouts run it, one episode at a time
    ctl = LinearGaussianController.constant(env.horizon, 4, 2, variance=0.1)
    with pytest.raises(UsageError, match=r"terminated at step 3 of 30 \(condition 0\)"):
        sample_rollouts(env, ctl, [0], 1, seed=0)


def _one_at_a_time(task):
    """The point mass without its lockstep methods: sample_rollouts runs gymnasium's reset and step."""
    env = PointMass(task)
    env.reset_batch = None
    return env


@pytest.mark.parametrize("physics", [{}, {"physics__walls": True, "physics__action_limit": 25.0},
                                     {"physics__actuation": "acceleration", "physics__speed_cap": 3.0},
                                     {"noise__mode": "initial"}])
def test_lockstep_rollouts_equal_rollouts_one_at_a_time(physics):
    """The point mass's lockstep batch against gymnasium's reset/step, rollout for rollout: each
    rollout has its own random streams and the physics' arithmetic per row is the same, so they agree
    bit for bit (walls hit and actions clipped where the physics has them); a network's products over
    a batch sum in another order than one state's, so its rollouts agree to rounding."""
    from emgps_casadi import Task
    from emgps_casadi.policy import GaussianMLPPolicy
    from emgps_casadi.policy.conditioned import ConditionedPolicy

    task = Task().replace(**physics)
    # far-reaching feedback with large exploration: walls and the action limit are met
    ctl = LinearGaussianController.constant(task.horizon, 4, 2, variance=60.0, F=-3 * np.eye(2, 4), e=[5.0, 150.0])
    net = GaussianMLPPolicy(nx=6, nu=2, horizon=task.horizon, initial_variance=2.0)
    policies = {"controller": ctl, "network on [x̃; target]": ConditionedPolicy(net, [5.0, 20.0]),
                "a plain callable": lambda k, x, rng: -x[:2] + rng.normal(size=2)}
    for name, policy in policies.items():
        a = sample_rollouts(PointMass(task), policy, [0, 1], 6, seed=4)
        b = sample_rollouts(_one_at_a_time(task), policy, [0, 1], 6, seed=4)
        for field in ("states", "observations", "actions", "applied", "costs", "env_rewards", "condition"):
            if name.startswith("network"):
                np.testing.assert_allclose(getattr(a, field), getattr(b, field), rtol=1e-10, atol=1e-10,
                                           err_msg=f"{name}: {field}")
            else:
                np.testing.assert_array_equal(getattr(a, field), getattr(b, field), err_msg=f"{name}: {field}")
        if "walls" in str(physics) and name == "controller":
            assert a.clipped().sum() > 0 and np.any(a.states[:, 1:, 1] == 39.5)  # the ceiling, radius 0.5 below y = 40
    # an action that is not finite is named with its condition, in lockstep too
    with pytest.raises(FloatingPointError, match=r"non-finite action at step 2 \(condition 1\)"):
        sample_rollouts(PointMass(task), lambda k, x, r: np.full(2, np.nan if k == 2 else 0.0), [1], 2)


def test_reacher_rollouts_record_applied_actions_costs_and_the_envs_own_reward():
    """Clipped torques, the task's cost on what was applied, and Reacher-v5's reward beside it (SPEC §12)."""
    from pathlib import Path

    from emgps_casadi.config import load_task
    from emgps_casadi.controllers import LinearGaussianController
    from emgps_casadi.envs.reacher import fingertip
    from emgps_casadi.tasks import system_of

    task = load_task(Path(__file__).resolve().parents[1] / "models" / "reacher.toml").replace(horizon=6)
    system = system_of(task)
    ctl = LinearGaussianController.constant(6, 4, 2, e=np.array([3.0, -0.5]), variance=1e-12)
    traj = sample_rollouts(system.make_env(), ctl, [0, 1], 2, seed=3)
    np.testing.assert_allclose(traj.applied[..., 0], 1.0)  # 3 clipped to the bound
    np.testing.assert_allclose(traj.applied[..., 1], traj.actions[..., 1])  # -0.5 inside it
    np.testing.assert_array_equal(traj.clipped(), [6, 6, 6, 6])
    targets = np.array([task.conditions[c].target for c in traj.condition])
    tip = fingertip(traj.states)  # [N, K+1, 2]
    dist2 = np.sum((tip - targets[:, None]) ** 2, axis=-1)
    expected = dist2[:, :-1] + 1e-3 * np.sum(traj.applied**2, axis=-1)
    expected[:, -1] += 10.0 * dist2[:, -1] + 1e-3 * np.sum(traj.states[:, -1, 2:] ** 2, axis=-1)
    np.testing.assert_allclose(traj.costs, expected, rtol=1e-10)
    own = -np.sqrt(dist2[:, 1:]) - np.sum(traj.applied**2, axis=-1)  # Reacher-v5: −‖p_{k+1} − t‖ − ‖u_k‖²
    # to 1e-5: Reacher-v5 measures between the bodies' centres of mass, the fingertip here is its frame
    np.testing.assert_allclose(traj.env_rewards, own, atol=1e-5)
    assert np.abs(traj.env_rewards - own).max() > 0  # and it is the environment's own number, not ours


def test_only_an_environment_whose_step_is_its_lockstep_step_runs_in_lockstep():
    """A system of one's own that changes the point mass's step is sampled through that step."""
    from emgps_casadi.rollouts import runs_in_lockstep

    class Doubled(PointMass):
        def step(self, action):
            return super().step(2.0 * np.asarray(action))

    class Batched(Doubled):  # one that also gives the batch form of its step
        def step_batch(self, actions):
            return super().step_batch(2.0 * np.asarray(actions))

    replaced = PointMass(horizon=5)
    replaced.step = lambda u: PointMass.step(replaced, 2.0 * np.asarray(u))
    assert runs_in_lockstep(PointMass()) and runs_in_lockstep(Batched())
    assert not runs_in_lockstep(Doubled()) and not runs_in_lockstep(replaced)
    ctl = LinearGaussianController.constant(5, 4, 2, e=np.array([1.0, 1.0]), variance=1e-12)
    doubled = [sample_rollouts(e, ctl, [0], 2, seed=0).states for e in (Doubled(horizon=5), replaced, Batched(horizon=5))]
    plain = sample_rollouts(PointMass(horizon=5), ctl, [0], 2, seed=0).states
    assert np.abs(doubled[0] - plain).max() > 0.1
    for other in doubled[1:]:
        np.testing.assert_array_equal(other, doubled[0])
