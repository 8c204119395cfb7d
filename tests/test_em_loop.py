"""The real EM loop on the point mass: it runs, records what the study needs, and resumes."""

import json

import numpy as np
import pytest

from emgps_casadi.config import Task
from emgps_casadi.controllers import LinearGaussianController
from emgps_casadi.em import EMSettings, EMTrajectoryOptimizer, load_controllers
from emgps_casadi.envs import PointMass, drift_controller


def weak_controller(K):
    return LinearGaussianController.constant(K, 4, 2, e=[3.35, 10.55], variance=0.5)


def quick_settings(**kw):
    base = dict(mode="quadratic", covariance_update="mstep", latent="state-action", rollouts_per_condition=10,
                evaluation_rollouts=20, seed=3)
    base.update(kw)
    return EMSettings.paper(**base)


@pytest.fixture(scope="module")
def env():
    return PointMass(Task())


def test_loop_lowers_the_true_cost_on_fresh_rollouts(env):
    """Like with like: the true cost-to-go of θ⁰ and of θ² on fresh rollouts of the true system."""
    opt = EMTrajectoryOptimizer(env.cost, EMSettings(rollouts_per_condition=10, evaluation_rollouts=100, seed=3))
    ctls, recs = opt.run(env, drift_controller(env.task, 0.5), iterations=2, conditions=[0])
    assert [r.iteration for r in recs] == [0, 1, 2]
    assert all(len(r.em) == 1 for r in recs[:2]) and recs[2].em == []
    first, last = recs[0], recs[2]
    assert first.true_cost - last.true_cost > 5 * np.hypot(first.true_cost_se, last.true_cost_se)
    for r in recs:
        assert np.isfinite(r.true_cost) and r.true_cost_se > 0 and r.final_distance >= 0
        assert 0.0 <= r.success_rate <= 1.0
        assert r.reference["oracle"] == pytest.approx(256.5, abs=0.1) and r.reference["lqr"] > r.reference["oracle"]
    assert set(recs[0].seconds) == {"sampling", "fit", "build", "estep", "mstep", "covariance"}
    assert isinstance(ctls[0], LinearGaussianController)


def test_data_mode_conditions_on_the_controller_that_sampled(env):
    from emgps_casadi.dynamics import DynamicsSettings, with_exploration

    dyn = DynamicsSettings.for_task(env.task)
    ctl0 = LinearGaussianController.constant(30, 4, 2, e=[3.35, 10.55], variance=0.01)
    opt = EMTrajectoryOptimizer(env.cost, quick_settings(mode="data", latent="state"))
    _, recs = opt.run(env, ctl0, iterations=1, conditions=[0], dynamics_settings=dyn)
    explorer = with_exploration(ctl0, dyn.exploration_variance)
    assert dyn.exploration_variance > 0.01
    assert recs[0].em[0]["trace_sum_before"] == pytest.approx(float(np.sum(explorer.chol**2)))


def test_loop_resumes_where_it_stopped(env, tmp_path):
    opt = EMTrajectoryOptimizer(env.cost, quick_settings())
    _, once = opt.run(env, weak_controller(30), iterations=2, conditions=[0])
    opt.run(env, weak_controller(30), iterations=1, conditions=[0], out_dir=tmp_path)
    saved = json.loads((tmp_path / "history.json").read_text())
    assert saved["completed_iterations"] == 1
    ctls, resumed = opt.run(env, weak_controller(30), iterations=2, conditions=[0], out_dir=tmp_path)
    assert [r.iteration for r in resumed] == [0, 1, 2]
    for a, b in zip(once, resumed):
        assert a.true_cost == pytest.approx(b.true_cost, rel=1e-9)
    np.testing.assert_allclose(load_controllers(tmp_path / "controllers.npz")[0].e, ctls[0].e)


def test_loop_rejects_mismatched_settings(env):
    from emgps_casadi.dynamics import DynamicsSettings

    opt = EMTrajectoryOptimizer(env.cost, quick_settings())
    with pytest.raises(ValueError, match="cost_channel"):
        opt.run(env, weak_controller(30), 1, dynamics_settings=DynamicsSettings(measurement_noise=0.3, cost_channel="exp"))
    with pytest.raises(ValueError, match="2 conditions"):
        opt.run(env, [weak_controller(30)] * 3, 1)
