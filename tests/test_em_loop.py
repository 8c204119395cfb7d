"""The real EM loop on the point mass: it runs, records what the study needs, and resumes."""

import json

import numpy as np
import pytest

from emgps_casadi.config import Task
from emgps_casadi.controllers import LinearGaussianController
from emgps_casadi.em import EMSettings, EMTrajectoryOptimizer, load_controllers
from emgps_casadi.envs import PointMass


def weak_controller(K):
    return LinearGaussianController.constant(K, 4, 2, e=[3.35, 10.55], variance=0.5)


def quick_settings(**kw):
    base = dict(mode="quadratic", covariance_update="mstep", latent="state-action", rollouts_per_condition=10,
                evaluation_rollouts=20, seed=3)
    base.update(kw)
    return EMSettings(**base)


@pytest.fixture(scope="module")
def env():
    return PointMass(Task())


def test_loop_records_and_lowers_the_predicted_cost(env):
    opt = EMTrajectoryOptimizer(env.cost, quick_settings())
    ctls, recs = opt.run(env, None, weak_controller(30), iterations=2, conditions=[0])
    assert [r.iteration for r in recs] == [0, 1, 2]
    assert all(len(r.em) == 1 for r in recs[:2]) and recs[2].em == []
    for r in recs:
        assert np.isfinite(r.true_cost) and r.true_cost_se > 0 and r.final_distance >= 0
    # the EM step improves the model's own prediction of the cost-to-go
    assert recs[0].em[0]["predicted_cost"] < recs[0].true_cost
    assert isinstance(ctls[0], LinearGaussianController)


def test_loop_resumes_where_it_stopped(env, tmp_path):
    opt = EMTrajectoryOptimizer(env.cost, quick_settings())
    _, once = opt.run(env, None, weak_controller(30), iterations=2, conditions=[0])
    opt.run(env, None, weak_controller(30), iterations=1, conditions=[0], out_dir=tmp_path)
    saved = json.loads((tmp_path / "history.json").read_text())
    assert saved["completed_iterations"] == 1
    ctls, resumed = opt.run(env, None, weak_controller(30), iterations=2, conditions=[0], out_dir=tmp_path)
    assert [r.iteration for r in resumed] == [0, 1, 2]
    for a, b in zip(once, resumed):
        assert a.true_cost == pytest.approx(b.true_cost, rel=1e-9)
    np.testing.assert_allclose(load_controllers(tmp_path / "controllers.npz")[0].e, ctls[0].e)


def test_loop_rejects_mismatched_settings(env):
    from emgps_casadi.dynamics import DynamicsSettings

    opt = EMTrajectoryOptimizer(env.cost, quick_settings())
    with pytest.raises(ValueError, match="cost_channel"):
        opt.run(env, None, weak_controller(30), 1, dynamics_settings=DynamicsSettings(measurement_noise=0.3, cost_channel="exp"))
    with pytest.raises(ValueError, match="2 conditions"):
        opt.run(env, None, [weak_controller(30)] * 3, 1)
