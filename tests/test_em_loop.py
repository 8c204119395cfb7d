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
    import casadi

    assert saved["versions"]["casadi"] == casadi.__version__  # stored beside the results
    ctls, resumed = opt.run(env, weak_controller(30), iterations=2, conditions=[0], out_dir=tmp_path)
    assert [r.iteration for r in resumed] == [0, 1, 2]
    for a, b in zip(once, resumed):
        assert a.true_cost == pytest.approx(b.true_cost, rel=1e-9)
    np.testing.assert_allclose(load_controllers(tmp_path / "controllers.npz")[0].e, ctls[0].e)


def test_loop_rejects_mismatched_settings(env):
    from emgps_casadi.dynamics import DynamicsSettings

    opt = EMTrajectoryOptimizer(env.cost, quick_settings())
    with pytest.raises(ValueError, match="cost_channel"):
        opt.run(env, weak_controller(30), 1, dynamics_settings=DynamicsSettings(measurement_variance=0.3, cost_channel="exp"))
    with pytest.raises(ValueError, match="2 conditions"):
        opt.run(env, [weak_controller(30)] * 3, 1)


def test_loop_refuses_to_resume_another_configuration_or_fewer_iterations(env, tmp_path):
    from emgps_casadi.config import UsageError

    opt = EMTrajectoryOptimizer(env.cost, quick_settings())
    short = PointMass(Task(horizon=10))
    opt.run(short, weak_controller(10), iterations=1, conditions=[0], out_dir=tmp_path)
    before = (tmp_path / "history.json").read_text()
    with pytest.raises(UsageError, match="a different conditions;"):
        opt.run(short, [weak_controller(10)] * 2, iterations=2, out_dir=tmp_path)
    with pytest.raises(UsageError, match="a different settings.cost_weight;"):
        EMTrajectoryOptimizer(env.cost, quick_settings(cost_weight=0.5)).run(
            short, weak_controller(10), iterations=2, conditions=[0], out_dir=tmp_path)
    with pytest.raises(UsageError, match="a different initial_controllers;"):
        opt.run(short, weak_controller(10).with_params(e=np.zeros((10, 2))), iterations=2, conditions=[0],
                out_dir=tmp_path)
    assert (tmp_path / "history.json").read_text() == before
    hist = json.loads(before)
    hist["completed_iterations"] = 3  # as a longer run would leave it
    (tmp_path / "history.json").write_text(json.dumps(hist))
    with pytest.raises(UsageError, match="already holds 3 iterations, more than the 2 asked for"):
        opt.run(short, weak_controller(10), iterations=2, conditions=[0], out_dir=tmp_path)


@pytest.mark.parametrize("kwargs, match", [
    (dict(iterations=0), "iterations: must be an integer of at least 1, got 0"),
    (dict(iterations=-1), "iterations: must be an integer of at least 1, got -1"),
    (dict(conditions=[2]), r"conditions: \[2\] is not a non-empty list"),
    (dict(conditions=[]), r"conditions: \[\] is not a non-empty list"),
    (dict(conditions=[0, 0]), r"conditions: \[0, 0\] is not a non-empty list of distinct"),
    (dict(controller0=LinearGaussianController.constant(10, 4, 2)), r"controller0: \(K, nx, nu\) = \(10, 4, 2\)"),
])
def test_loop_names_an_impossible_argument(env, kwargs, match):
    from emgps_casadi.config import UsageError

    opt = EMTrajectoryOptimizer(env.cost, quick_settings())
    args = dict(controller0=weak_controller(30), iterations=1, conditions=[0]) | kwargs
    with pytest.raises(UsageError, match=match):
        opt.run(env, args.pop("controller0"), **args)


@pytest.mark.parametrize("changes, match", [
    (dict(evaluation_rollouts=1), "evaluation_rollouts: must be an integer >= 2, got 1"),
    (dict(rollouts_per_condition=0), "rollouts_per_condition: must be an integer >= 1, got 0"),
    (dict(cost_weight=0.0), "cost_weight: must be a positive number, got 0.0"),
    (dict(seed=-1), "seed: must be a non-negative integer or None, got -1"),
    (dict(iw_prior_dof="1"), "iw_prior_dof: must be a non-negative number"),
    (dict(nonsense=1), "nonsense: unknown EM setting"),
])
def test_settings_name_an_impossible_value(changes, match):
    from emgps_casadi import UsageError

    with pytest.raises(UsageError, match=match):
        EMSettings().replace(**changes)
    assert issubclass(UsageError, ValueError)


def test_an_ipopt_error_in_the_mstep_says_where(monkeypatch):
    """CasADi raises when the solver call itself breaks: the loop re-raises it with where it happened."""
    from emgps_casadi.em import optimizer

    def broken(**kwargs):
        raise RuntimeError("Error in Function::call for 'mstep' [IpoptInterface]")

    def mstep_solver(*args):
        solver = real(*args)  # the cached one, its IPOPT call broken for this test only
        monkeypatch.setattr(solver, "solver", broken)
        return solver

    real = optimizer.mstep_solver
    monkeypatch.setattr(optimizer, "mstep_solver", mstep_solver)
    settings = quick_settings(rollouts_per_condition=4, evaluation_rollouts=4)
    short = PointMass(Task(horizon=10))
    opt = EMTrajectoryOptimizer(short.cost, settings)
    with pytest.raises(RuntimeError, match=r"at iteration 0, condition 0: M-step \(IPOPT\) failed at K=10: Error in") as caught:
        opt.run(short, weak_controller(10), iterations=1, conditions=[0])
    assert not isinstance(caught.value, ValueError)


def test_an_ipopt_error_in_the_identification_keeps_the_start_and_says_so(monkeypatch):
    from emgps_casadi.dynamics import identification
    from emgps_casadi.rollouts import sample_rollouts

    short = PointMass(Task(horizon=10))
    traj = sample_rollouts(short, weak_controller(10), [0], 4, seed=0)
    R = 0.3 * np.eye(4)
    init = identification.naive_fit(traj.observations, traj.actions, R)

    def broken(*args):
        def call(**kwargs):
            raise RuntimeError("Error in Function::call for 'identify'\n  [IpoptInterface] boom")
        return call

    monkeypatch.setattr(identification, "_solver", broken)
    model = identification.ipopt_fit(traj.observations, traj.actions, R, init)
    assert model.method == "naive" and not model.converged
    assert any("latent-ipopt: IPOPT raised an error (Error in Function::call for 'identify' [IpoptInterface] boom)"
               in e for e in model.events)
    assert any("kept the start, a naive fit" in e for e in model.events)
    np.testing.assert_allclose(model.A, init.A)


def test_an_ipopt_error_in_the_exact_model_optimum_says_where(monkeypatch):
    from emgps_casadi.evaluation import yardsticks as reference

    task = Task(horizon=10)
    nlp = reference._oracle_nlp(10, 4, 2)

    def broken(**kwargs):
        raise RuntimeError("Error in Function::call for 'oracle'")

    monkeypatch.setattr(nlp, "solver", broken)
    with pytest.raises(RuntimeError, match=r"exact-model optimum \(IPOPT\) failed for condition 1 at K=10"):
        reference.exact_model_optimum(task, 1, start=reference.noise_blind_lqr(task, 1).controller)


def test_a_rollout_batch_with_non_finite_states_is_fitted_without_them_and_recorded(env, monkeypatch):
    """Fault injection: one sampled rollout overflows (inf states, NaN costs); the loop drops it and goes on."""
    import emgps_casadi.em.loop as loop_module

    real = loop_module.sample_rollouts
    calls = {"n": 0}

    def overflowing(env_, policy, conditions, n, seed=None, **kw):
        traj = real(env_, policy, conditions, n, seed=seed, **kw)
        calls["n"] += 1
        if calls["n"] == 1:  # the first fit batch (the evaluations sample through evaluation.fresh_rollouts)
            traj.states[1, 5:] = np.inf
            traj.costs[1, 5:] = np.nan
        return traj

    monkeypatch.setattr(loop_module, "sample_rollouts", overflowing)
    opt = EMTrajectoryOptimizer(env.cost, quick_settings())
    ctls, records = opt.run(env, weak_controller(30), iterations=1, conditions=[0])
    first = records[0]
    assert first.events and first.events[0].startswith("rollouts-dropped: 1 of")
    assert "(rollouts [1], condition 0)" in first.events[0]
    assert first.fit_report["n_rollouts"] == quick_settings().rollouts_per_condition - 1
    assert np.all(np.isfinite(ctls[0].F)) and records[-1].iteration == 1
