"""The GPS baselines' loop (SPEC §8): step rules, checkpoints, resume, and learning on the point mass."""

import json

import numpy as np
import pytest

from emgps_casadi.config import Task
from emgps_casadi.controllers import LinearGaussianController, load_controllers
from emgps_casadi.dynamics.exact import exact_model
from emgps_casadi.gps import ConditionState, GPSSettings, load_states, run_gps, save_states
from emgps_casadi.em.cost_to_go import predicted_cost_to_go
from emgps_casadi.gps import mdgps
from emgps_casadi.gps.step_rules import laplace_improvements, laplace_step_multipliers, residual_step_multipliers
from emgps_casadi.trajopt import finite_horizon_lqr
from emgps_casadi.envs import exact_linear_dynamics


def small_task(noise=0.3, horizon=12):
    return Task(horizon=horizon).replace(noise__variance=noise)


def test_residual_rule_hand_computed():
    # cost-to-go of |Y| from each step: [21, 11, 1]; of |R|: [1, 1, 0.5] -> ratios 0.048, 0.091, 0.5
    Y = np.array([[10.0, 10.0, 1.0]])
    R = np.array([[0.0, -0.5, 0.5]])
    mult = residual_step_multipliers(R, Y, np.ones(3), low=np.full(3, 0.1), high=np.full(3, 1.5))
    np.testing.assert_allclose(mult, [1.5, 1.0, 0.5])  # doubled (clipped at 1.5), kept, halved
    low = residual_step_multipliers(R, Y, np.full(3, 0.15), low=np.full(3, 0.1), high=np.full(3, 9.0))
    np.testing.assert_allclose(low, [0.3, 0.15, 0.1])  # halved to 0.075, clipped at 0.1


def test_laplace_rule_grows_the_step_when_the_policy_delivers_what_was_promised():
    task = small_task(noise=0.0)
    model = exact_model(task, 0)
    A, B, c = exact_linear_dynamics(task)
    cost = task.make_cost()
    lqr = finite_horizon_lqr(A, B, c, cost, task.horizon, variance=0.1)
    weak = lqr.with_params(e=lqr.e + 1.0)
    previous = {"model": model, "linearization": weak, "controller": lqr}
    # the new policy linearisation is the promised controller: actual = predicted, multiplier x5 (clipped to high)
    predicted, actual = laplace_improvements(cost, previous, lqr, model)
    assert predicted > 0 and actual == pytest.approx(predicted)
    assert laplace_step_multipliers([predicted], [actual], [1.0], 0.01, 3.0).multipliers[0] == 3.0
    # the policy did not move at all: no actual gain, the multiplier halves
    predicted, actual = laplace_improvements(cost, previous, weak, model)
    assert actual == pytest.approx(0.0, abs=1e-9)
    assert laplace_step_multipliers([predicted], [actual], [1.0], 0.01, 3.0).multipliers[0] == pytest.approx(0.5)


def gps_laplace_factor(predicted, actual):
    """GPS's ``_set_new_mult`` factor from the improvements averaged over the conditions, by hand."""
    p, a = np.mean(predicted), np.mean(actual)
    return min(5.0, max(0.1, p / (2.0 * max(1e-4, p - a))))


def two_condition_states():
    """Two conditions of MD-GPS: the policy delivered all it was promised at the first, nothing at the second."""
    task = small_task(noise=0.0)
    cost = task.make_cost()
    A, B, c = exact_linear_dynamics(task)
    states, models, lins = [], [], []
    for cond, (shift, delivered) in enumerate(((1.0, True), (2.0, False))):
        model = exact_model(task, cond)
        lqr = finite_horizon_lqr(A, B, c, cost, task.horizon, variance=0.1)
        weak = lqr.with_params(e=lqr.e + shift)
        previous = {"model": model, "linearization": weak, "controller": lqr}
        states.append(ConditionState(lqr, np.array(1.0), np.array(1.0), previous))
        models.append(model)
        lins.append(lqr if delivered else weak)
    return task, cost, states, models, lins


def test_laplace_rule_gives_every_condition_one_multiplier_from_the_averaged_improvements():
    task, cost, states, models, lins = two_condition_states()
    settings = GPSSettings(algorithm="gps-md", min_step_mult=0.01, max_step_mult=10.0)
    # the improvements, from the Laplace costs written out (the base is the previous linearisation's)
    predicted, actual = [], []
    for st, model, lin in zip(states, models, lins):
        base = predicted_cost_to_go(st.previous["model"], st.previous["linearization"], cost)
        predicted.append(base - predicted_cost_to_go(st.previous["model"], st.previous["controller"], cost))
        actual.append(base - predicted_cost_to_go(model, lin, cost))
    assert actual[0] == pytest.approx(predicted[0]) and actual[1] == pytest.approx(0.0, abs=1e-9)
    factor = gps_laplace_factor(predicted, actual)
    # each condition alone would have grown fivefold and halved: the shared factor lies between
    assert 0.5 < factor < 5.0
    new, infos = mdgps.adjust_steps(states, models, lins, cost, settings)
    got = [float(st.step_mult) for st in new]
    assert got[0] == got[1] == pytest.approx(factor, rel=1e-12)
    for info, p, a in zip(infos, predicted, actual):
        assert info["predicted_improvement"] == pytest.approx(p) and info["actual_improvement"] == pytest.approx(a)
        assert info["step_factor"] == pytest.approx(factor, rel=1e-12)
    # multipliers that differ (a resumed or hand-made state) keep their ratio: one factor, then the bounds
    states[1].step_mult = np.array(0.02)
    new, _ = mdgps.adjust_steps(states, models, lins, cost, settings)
    np.testing.assert_allclose([float(st.step_mult) for st in new], [factor, max(0.01, 0.02 * factor)], rtol=1e-12)
    with pytest.raises(ValueError, match="one value per condition"):
        laplace_step_multipliers([1.0, 2.0], [1.0], [1.0, 1.0], 0.01, 10.0)


def test_md_gps_shares_the_multiplier_across_conditions_and_resumes(tmp_path):
    task = small_task()
    settings = GPSSettings(algorithm="gps-md", **FAST)
    whole = run_gps(task, settings, iterations=3, conditions=[0, 1], out_dir=tmp_path / "whole")
    run_gps(task, settings, iterations=2, conditions=[0, 1], out_dir=tmp_path / "split")
    split = run_gps(task, settings, iterations=3, conditions=[0, 1], out_dir=tmp_path / "split")
    for res in (whole, split):
        by = {(r.iteration, r.condition): r.cstep for r in res.records if r.iteration > 0}
        for i in (2, 3):  # the rule adjusts from the second C-step on
            pair = [by[i, c] for c in (0, 1)]
            factor = gps_laplace_factor([p["predicted_improvement"] for p in pair],
                                        [p["actual_improvement"] for p in pair])
            for c in (0, 1):
                expected = np.clip(factor * by[i - 1, c]["step_mult"], settings.min_step_mult, settings.max_step_mult)
                assert by[i, c]["step_mult"] == pytest.approx(expected, rel=1e-12)
            assert pair[0]["step_mult"] == pair[1]["step_mult"]
    for a, b in zip(split.controllers, whole.controllers):
        np.testing.assert_allclose(a.e, b.e, rtol=1e-6, atol=1e-8)


def test_states_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    K, nx, nu = 4, 4, 2

    def ctl():
        return LinearGaussianController(rng.standard_normal((K, nu, nx)), rng.standard_normal((K, nu)),
                                        np.broadcast_to(np.eye(nu), (K, nu, nu)).copy())

    model = exact_model(small_task(horizon=K), 0)
    states = [ConditionState(ctl(), np.ones(K), np.full(K, 2.0)),
              ConditionState(ctl(), np.array(3.0), np.array(0.5), {"model": model, "linearization": ctl(),
                                                                    "controller": ctl()})]
    save_states(tmp_path / "s.npz", states)
    back = load_states(tmp_path / "s.npz")
    assert back[0].previous is None
    np.testing.assert_array_equal(back[1].previous["model"].Ad, model.Ad)
    np.testing.assert_array_equal(back[1].previous["linearization"].F, states[1].previous["linearization"].F)
    for a, b in zip(states, back):
        np.testing.assert_array_equal(a.controller.e, b.controller.e)
        np.testing.assert_array_equal(a.step_mult, b.step_mult)


FAST = dict(rollouts_per_condition=4, evaluation_rollouts=4)


@pytest.mark.parametrize("algorithm", ["gps-pi", "gps-ilqg", "gps-md"])
def test_each_algorithm_runs_checkpoints_and_resumes_to_the_same_result(tmp_path, algorithm):
    task = small_task()
    settings = GPSSettings(algorithm=algorithm, **FAST)
    whole = run_gps(task, settings, iterations=2, conditions=[0], out_dir=tmp_path / "whole")
    run_gps(task, settings, iterations=1, conditions=[0], out_dir=tmp_path / "split")
    split = run_gps(task, settings, iterations=2, conditions=[0], out_dir=tmp_path / "split")
    np.testing.assert_allclose(split.controllers[0].e, whole.controllers[0].e, rtol=1e-6, atol=1e-8)
    hist = json.loads((tmp_path / "split" / "history.json").read_text())
    assert hist["completed_iterations"] == 2 and hist["algorithm"] == algorithm
    assert [r["iteration"] for r in hist["records"]] == [0, 1, 2]
    assert hist["records"][0]["policy"] is None and hist["records"][2]["policy"]["true_cost"] > 0
    np.testing.assert_array_equal(load_controllers(tmp_path / "split" / "controllers.npz")[0].e,
                                  split.controllers[0].e)
    assert (tmp_path / "split" / "policy.pt").exists()


def test_a_folder_with_other_settings_is_refused(tmp_path):
    task = small_task()
    run_gps(task, GPSSettings(algorithm="gps-md", **FAST), iterations=1, conditions=[0], out_dir=tmp_path)
    with pytest.raises(ValueError, match="settings.kl_step"):
        run_gps(task, GPSSettings(algorithm="gps-md", kl_step=0.5, **FAST), iterations=2, conditions=[0],
                out_dir=tmp_path)
    with pytest.raises(ValueError, match="more than the 0|at least 1"):
        run_gps(task, GPSSettings(algorithm="gps-md", **FAST), iterations=0, conditions=[0], out_dir=tmp_path)


def test_settings_reject_unknown_options():
    with pytest.raises(ValueError, match="algorithm: unknown option 'gps-badmm'"):
        GPSSettings(algorithm="gps-badmm")
    with pytest.raises(ValueError, match="kl_stepp: unknown GPS setting"):
        GPSSettings().replace(kl_stepp=1.0)
    s = GPSSettings(algorithm="gps-ilqg", kl_step=0.7)
    assert GPSSettings.from_dict(json.loads(json.dumps(s.to_dict()))) == s


@pytest.fixture(scope="module")
def noise_free_optimum():
    task = Task().replace(noise__variance=0.0)
    A, B, c = exact_linear_dynamics(task)
    lqr = finite_horizon_lqr(A, B, c, task.make_cost(), task.horizon, variance=1e-4)
    from emgps_casadi.em import evaluate_controller
    from emgps_casadi.envs import PointMass

    return task, evaluate_controller(PointMass(task), lqr, 0, 20, 0)["true_cost"]


@pytest.mark.parametrize("seed", range(5))
def test_md_gps_learns_the_noise_free_point_mass_on_every_seed(noise_free_optimum, seed):
    # the implementation check behind the noisy study: with exact measurements the GPS-style fit
    # is unbiased, and the global policy must come close to the LQR optimum from the zero start on
    # every seed, without the divergent iteration that the uncentred linearisation caused (its
    # outcome flipped with the BLAS kernel's rounding: 210 353 against the optimum's 254)
    task, optimum = noise_free_optimum
    # the default multiplier bounds (GPS's MD example's): with GPS's generic (0.01, 10) seed 1 still
    # diverged under OpenBLAS's Sandybridge kernel (784 → 44 257 at iteration 5), not under Haswell
    settings = GPSSettings(algorithm="gps-md", initialisation="zero", initial_variance=5.0, kl_step=1.0,
                           rollouts_per_condition=10, evaluation_rollouts=20, seed=seed)
    # how fast it closes in turns on the machine's rounding: after 10 iterations seed 0 was under
    # 1.75x the optimum on the machines before and at 2.02x (final distance 1.8) on an AMD EPYC with
    # OpenBLAS's Haswell kernel; after 14 at most 1.59x (0.32) there and 1.35x under Sandybridge's
    # kernel, over seeds 0-4; the zero start is ~23x
    res = run_gps(task, settings, iterations=14, conditions=[0])
    costs = [r.policy["true_cost"] for r in res.records if r.policy]
    assert res.records[0].controller["true_cost"] > 10 * optimum
    assert all(b < 2.0 * a for a, b in zip(costs, costs[1:])), costs  # no divergent iteration
    assert costs[-1] < 1.75 * optimum, (costs, optimum)
    assert res.records[-1].policy["final_distance"] < 1.0


def test_a_rollout_batch_with_non_finite_states_is_used_without_them_and_recorded(monkeypatch):
    """Fault injection: one sampled rollout overflows; the baseline's loop drops it, goes on, and says so."""
    import emgps_casadi.gps.loop as loop_module

    real = loop_module.sample_rollouts
    calls = {"n": 0}

    def overflowing(env_, policy, conditions, n, seed=None, **kw):
        traj = real(env_, policy, conditions, n, seed=seed, **kw)
        calls["n"] += 1
        if calls["n"] == 1:  # the first iteration's samples
            traj.states[2, 3:] = np.inf
            traj.costs[2, 3:] = np.nan
        return traj

    monkeypatch.setattr(loop_module, "sample_rollouts", overflowing)
    res = run_gps(small_task(), GPSSettings(algorithm="gps-md", **FAST), iterations=1, conditions=[0])
    first = [r for r in res.records if r.iteration == 1][0]
    assert any(e.startswith("rollouts-dropped: 1 of") and "(rollouts [2], condition 0)" in e for e in first.events)
    assert np.all(np.isfinite(res.controllers[0].F))
