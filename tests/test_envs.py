"""The pymunk point mass against the closed form of SPEC §1, seeding and the gymnasium checker."""

import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from emgps_casadi.config import Task
from emgps_casadi.envs import PointMass
from emgps_casadi.errors import UsageError


def closed_form_step(x, u, dt=0.05, g=(0.0, -10.0), c=0.1, actuation="velocity"):
    """SPEC §1 written out independently of the package: Box2D's damping, then p' = p + dt v'."""
    g = np.asarray(g)
    if actuation == "velocity":
        v = (u + g * dt) * (1 - c * dt)
    else:
        v = (x[2:] + (u + g) * dt) * (1 - c * dt)
    return np.concatenate([x[:2] + dt * v, v])


@pytest.mark.parametrize("actuation", ["velocity", "acceleration"])
def test_physics_matches_closed_form_each_step(actuation):
    env = PointMass(noise=0.0, actuation=actuation)
    rng = np.random.default_rng(1)
    _, info = env.reset(seed=3, options={"x0": [1.0, 4.0, -2.0, 3.0]})
    x = info["state"]
    for _ in range(env.horizon):
        u = rng.normal(scale=8.0, size=2)
        _, _, _, _, info = env.step(u)
        np.testing.assert_allclose(info["state"], closed_form_step(x, u, actuation=actuation), rtol=0, atol=1e-9)
        x = info["state"]


def test_physics_with_other_parameters():
    task = Task().replace(physics__dt=0.1, physics__damping=0.5, physics__gravity=[0.5, -3.0])
    env = PointMass(task, noise=0.0)
    _, info = env.reset(seed=0)
    x = info["state"]
    u = np.array([1.0, -2.0])
    _, _, _, _, info = env.step(u)
    np.testing.assert_allclose(info["state"], closed_form_step(x, u, dt=0.1, g=(0.5, -3.0), c=0.5), atol=1e-9)


def test_measurement_noise_statistics():
    env = PointMass(noise=0.3)
    errs = []
    for s in range(200):
        obs, info = env.reset(seed=s)
        errs.append(obs - info["state"])
    errs = np.array(errs)
    assert abs(errs.mean()) < 0.05
    np.testing.assert_allclose(errs.var(axis=0), 0.3, rtol=0.25)


def test_initial_noise_mode_measures_exactly_but_perturbs_the_start():
    env = PointMass(noise=0.3, noise_mode="initial")
    starts = []
    for s in range(200):
        obs, info = env.reset(seed=s, options={"x0": [0.0, 5.0, 0.0, 0.0]})
        np.testing.assert_array_equal(obs, info["state"])
        obs, _, _, _, info = env.step(np.zeros(2))
        np.testing.assert_array_equal(obs, info["state"])
        starts.append(env.reset(seed=s, options={"x0": [0.0, 5.0, 0.0, 0.0]})[1]["state"])
    np.testing.assert_allclose(np.var(starts, axis=0), 0.3, rtol=0.25)


def test_conditions_and_truncation():
    env = PointMass(noise=0.0)
    means = [np.mean([env.reset(seed=s, options={"condition": c})[1]["state"] for s in range(300)], axis=0) for c in (0, 1)]
    np.testing.assert_allclose(means[0], [0, 5, 0, 0], atol=0.06)
    np.testing.assert_allclose(means[1], [2, 5.5, 0, 0], atol=0.06)
    env.reset(seed=0)
    flags = [env.step(np.zeros(2))[3] for _ in range(env.horizon)]
    assert flags == [False] * (env.horizon - 1) + [True]


def test_reward_is_negative_cost_on_true_state():
    env = PointMass()
    _, info = env.reset(seed=0)
    u = np.array([3.0, 4.0])
    _, reward, _, _, _ = env.step(u)
    assert reward == pytest.approx(-float(env.cost.value(info["state"], u)))


def test_seeded_determinism():
    def run(seed):
        env = PointMass()
        obs, _ = env.reset(seed=seed)
        out = [obs]
        for _ in range(5):
            out.append(env.step(np.ones(2))[0])
        return np.array(out)

    np.testing.assert_array_equal(run(7), run(7))
    assert not np.array_equal(run(7), run(8))


def test_check_env_and_registration():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # the checker's advice on unbounded Box spaces
        check_env(gym.make("emgps/PointMass-v0").unwrapped, skip_render_check=True)
        check_env(PointMass(actuation="acceleration"), skip_render_check=True)


def test_walls_stop_the_mass():
    task = Task().replace(physics__walls=True)
    env = PointMass(task, noise=0.0)
    env.reset(seed=0, options={"x0": [0.0, 5.0, 0.0, 0.0]})
    states = np.array([env.step(np.array([0.0, -30.0]))[4]["state"] for _ in range(30)])
    # Free flight while clear of the floor (SPEC §1): v' = (u + g·dt)(1 - c·dt), p' = p + dt·v'.
    dt, g, c = task.physics.dt, task.physics.gravity[1], task.physics.damping
    vy = (-30.0 + g * dt) * (1.0 - c * dt)
    np.testing.assert_allclose(states[:2], [[0.0, 5.0 + dt * vy, 0.0, vy], [0.0, 5.0 + 2 * dt * vy, 0.0, vy]],
                               rtol=1e-12, atol=1e-12)
    assert 5.0 + 3 * dt * vy < 0.5  # the third step would cross the floor
    # ... which stops it: the centre rests at py = 0 + radius 0.5 exactly, velocity zero, from then on.
    np.testing.assert_array_equal(states[2:], np.tile([0.0, 0.5, 0.0, 0.0], (28, 1)))


def test_speed_cap():
    env = PointMass(Task().replace(physics__speed_cap=40.0), noise=0.0)
    env.reset(seed=0)
    _, _, _, _, info = env.step(np.array([300.0, 0.0]))
    assert np.linalg.norm(info["state"][2:]) == pytest.approx(40.0)


@pytest.mark.parametrize(
    "options, match",
    [({"x0": [1.0, 2.0]}, r"^x0 .*: must have shape \(4,\), got \(2,\)"), ({"condition": 5}, "condition 5 out of range"), ({"x1": 0}, "unknown reset")],
)
def test_bad_reset_options(options, match):
    with pytest.raises(ValueError, match=match):
        PointMass().reset(seed=0, options=options)


def test_bad_action():
    env = PointMass()
    env.reset(seed=0)
    with pytest.raises(ValueError, match="shape"):
        env.step(np.zeros(3))
    with pytest.raises(ValueError, match="finite"):
        env.step(np.array([np.nan, 0.0]))


def test_lockstep_episodes_refuse_bad_input_by_name():
    env = PointMass()
    with pytest.raises(UsageError, match="step_batch before reset_batch"):
        env.step_batch(np.zeros((2, 2)))
    with pytest.raises(UsageError, match="one condition per seed, got 2 seeds and 1 conditions"):
        env.reset_batch([1, 2], [0])
    with pytest.raises(UsageError, match="condition 5 out of range"):
        env.reset_batch([1], [5])
    obs, states = env.reset_batch([1, 2, 3], [0, 1, 0])
    assert obs.shape == states.shape == (3, 4)
    with pytest.raises(ValueError, match=r"actions.*shape \(3, 2\)"):
        env.step_batch(np.zeros((2, 2)))
    with pytest.raises(ValueError, match="actions.*not finite|actions.*NaN"):
        env.step_batch(np.full((3, 2), np.nan))
