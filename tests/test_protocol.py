"""The evaluation protocol (SPEC §10): aggregates by hand, the test set's statistics, the yardsticks, the figures."""

import json

import numpy as np
import pytest
from matplotlib.figure import Figure

from emgps_casadi.config import Condition, Task
from emgps_casadi.controllers import LinearGaussianController
from emgps_casadi.envs import PointMass
from emgps_casadi.evaluation import (
    Evaluation, TestSet, evaluate_policy, make_test_set, noise_blind_lqr, reference_evaluations,
)
from emgps_casadi.evaluation.plots import (
    plot_action_density, plot_cost_boxplots, plot_state_statistics, plot_success,
)
from emgps_casadi.evaluation.success_test import SuccessTest, summarize
from emgps_casadi.rollouts import Trajectories


def _hand_built(K=3):
    """Four experiments, two test distributions × two rollouts, with known costs, tested states and actions.

    Tested state ``states[:, K-1]`` and action ``actions[:, K-2]`` (SPEC §10), ellipses around
    ``[5, 20]`` radii (0.8, 2.0) and ``0`` radii (0.4, 1.5):
      0: at the target, u = 0                 → success, distance 0
      1: (5.5, 21.5) (0.953 < 1), u = 0.2     → success, distance √(0.25 + 2.25)
      2: at the target, u = 1 (2.5² > 1)       → fails on the action, distance 0
      3: (9, 20), u = 1                        → fails, distance 4
    """
    N = 4
    states = np.zeros((N, K + 1, 4))
    states[:, K - 1, :2] = [[5.0, 20.0], [5.5, 21.5], [5.0, 20.0], [9.0, 20.0]]
    states[:, K, :2] = [[50.0, 50.0]] * N  # the last state does not count
    actions = np.zeros((N, K, 2))
    actions[1] = 0.2
    actions[2:] = 1.0
    costs = np.zeros((N, K))
    costs[:, 0] = [1.0, 2.0, 3.0, 10.0]  # cost-to-go 1, 2, 3, 10
    return Trajectories(states=states, observations=states + 0.1, actions=actions, costs=costs,
                        observed_costs=np.exp(-costs), condition=np.array([0, 0, 1, 1]))


def test_aggregates_by_hand():
    ev = Evaluation.from_trajectories(_hand_built())
    s = ev.summary()
    assert s["n_experiments"] == 4 and s["success"] == 2 and s["success_rate"] == 0.5
    np.testing.assert_array_equal(ev.success, [True, True, False, False])
    # linear-interpolation quartiles of (1, 2, 3, 10): positions 0.75, 1.5, 2.25
    assert s["cost_mean"] == pytest.approx(4.0)
    assert s["cost_median"] == pytest.approx(2.5)
    assert s["cost_q1"] == pytest.approx(1.75) and s["cost_q3"] == pytest.approx(3.0 + 0.25 * 7.0)
    assert s["cost_se"] == pytest.approx(np.sqrt(((9 + 4 + 1 + 36) / 3) / 4))
    np.testing.assert_allclose(ev.final_position, [[5, 20], [5.5, 21.5], [5, 20], [9, 20]])
    assert s["final_distance_mean"] == pytest.approx((np.sqrt(2.5) + 4.0) / 4)
    # distribution 0: actions 0 and 0.2 in every step and dimension, unbiased variance 0.2²/2 = 0.02;
    # distribution 1: equal actions, variance 0. Mean over experiments and steps: 0.01.
    np.testing.assert_allclose(ev.action_variance, [0.02, 0.02, 0.0, 0.0])
    assert s["action_var"] == pytest.approx(0.01)
    # the metrics module's summary agrees on what both compute
    m = summarize(_hand_built())
    assert (m["success"], m["cost_median"], m["cost_q1"]) == (s["success"], s["cost_median"], s["cost_q1"])


def test_action_variance_undefined_with_one_rollout_and_json_round_trip():
    traj = _hand_built()
    single = Evaluation.from_trajectories(traj.select([0, 2]))
    assert np.all(np.isnan(single.action_variance)) and single.summary()["action_var"] is None
    test_set = make_test_set(Task(), n_dists=2, seed=3)
    ev = Evaluation.from_trajectories(traj, test_set=test_set, seed=7)
    for e in (ev, single):
        text = json.dumps(e.to_dict(), allow_nan=False)  # plain JSON: no NaN, no arrays
        back = Evaluation.from_dict(json.loads(text))
        assert back.summary() == e.summary() and back.trajectories is None and "trajectories" not in text
        np.testing.assert_array_equal(back.success, e.success)
        np.testing.assert_array_equal(back.final_position, e.final_position)
    assert Evaluation.from_dict(json.loads(json.dumps(ev.to_dict()))).test_set == test_set
    with pytest.raises(ValueError, match="evaluations.*no trajectories"):
        plot_state_statistics({"read back": Evaluation.from_dict(ev.to_dict())})


def test_test_set_statistics_and_seeding():
    task = Task()
    ts = make_test_set(task, n_dists=4000, spread=0.5, seed=3)
    assert ts.source == tuple(j % 2 for j in range(4000))
    for c in (0, 1):
        means = ts.means[np.array(ts.source) == c]
        offsets = means - task.condition_mean(c)
        # positions: N(0, 0.5²), 2000 draws per coordinate (s.e. of the std about 0.008)
        np.testing.assert_allclose(offsets[:, :2].mean(axis=0), 0.0, atol=4 * 0.5 / np.sqrt(2000))
        np.testing.assert_allclose(offsets[:, :2].std(axis=0, ddof=1), 0.5, rtol=0.05)
        assert np.all(offsets[:, 2:] == 0.0)  # velocities as in training
    assert all(cond.cov == task.conditions[s].cov for cond, s in zip(ts.conditions, ts.source))
    ten = make_test_set(task)
    assert ten.n_dists == 10 and ten.source.count(0) == 5 and ten.seed == 0 and ten.spread == 0.5
    assert make_test_set(task) == ten and make_test_set(task, seed=1) != ten
    np.testing.assert_array_equal(make_test_set(task, n_dists=2, spread=0.0).means,
                                  [task.condition_mean(0), task.condition_mean(1)])
    assert TestSet.from_dict(json.loads(json.dumps(ten.to_dict()))) == ten
    # as a task: condition j is test distribution j, everything else unchanged
    test_task = ten.task(task)
    assert test_task.conditions == ten.conditions and test_task.horizon == task.horizon
    assert test_task.noise == task.noise and test_task.cost == task.cost
    _, info = PointMass(test_task).reset(seed=0, options={"condition": 9})
    assert np.linalg.norm(info["state"][:2] - ten.means[9, :2]) < 2.0
    for kwargs, name in (({"n_dists": 0}, "n_dists"), ({"spread": -1.0}, "spread")):
        with pytest.raises(ValueError, match=name):
            make_test_set(task, **kwargs)


@pytest.fixture(scope="module")
def lqr_evaluations():
    """The noise-blind LQR of condition 0 and a gain-free copy on a 2-distribution test set."""
    task = Task()
    ctl = noise_blind_lqr(task, 0).controller
    open_loop = ctl.with_params(F=np.zeros_like(ctl.F))
    ts = make_test_set(task, n_dists=2, seed=1)
    return task, ts, ctl, {"lqr": evaluate_policy(task, ctl, ts, n_rollouts=3, seed=5),
                           "open loop": evaluate_policy(task, open_loop, ts, n_rollouts=3, seed=5)}


def test_evaluate_policy_is_seeded_and_scored_on_the_true_states(lqr_evaluations):
    task, ts, ctl, evs = lqr_evaluations
    ev = evs["lqr"]
    again = evaluate_policy(task, ctl, ts, n_rollouts=3, seed=5)
    np.testing.assert_array_equal(again.cost_to_go, ev.cost_to_go)
    np.testing.assert_array_equal(again.trajectories.actions, ev.trajectories.actions)
    assert not np.allclose(evaluate_policy(task, ctl, ts, n_rollouts=3, seed=6).cost_to_go, ev.cost_to_go)
    # one policy per distribution (list or mapping) meets the same noise as one shared policy
    for per_dist in ([ctl, ctl], {0: ctl, 1: ctl}):
        np.testing.assert_array_equal(evaluate_policy(task, per_dist, ts, 3, seed=5).cost_to_go, ev.cost_to_go)
    # and so does a different policy: the same initial states (common random numbers)
    np.testing.assert_array_equal(evs["open loop"].trajectories.states[:, 0], ev.trajectories.states[:, 0])
    traj = ev.trajectories
    assert ev.n_experiments == 6 and list(ev.distribution) == [0, 0, 0, 1, 1, 1]
    # the cost-to-go is Σ_k Y_k on the true states, recomputed here from the printed cost (SPEC §1)
    dp = traj.states[:, :-1, :2] - np.array([5.0, 20.0])
    by_hand = np.sum(dp**2, axis=(1, 2)) + 5e-5 * np.sum(traj.actions**2, axis=(1, 2))
    np.testing.assert_allclose(ev.cost_to_go, by_hand, rtol=1e-12)
    assert np.abs(traj.observations - traj.states).max() > 0.1  # the policy saw noisy states
    np.testing.assert_allclose(traj.actions[:, 0], traj.observations[:, 0] @ ctl.F[0].T + ctl.e[0], atol=0.05)


def test_evaluate_policy_validates_its_input(lqr_evaluations):
    task, ts, ctl, _ = lqr_evaluations
    with pytest.raises(ValueError, match="n_rollouts"):
        evaluate_policy(task, ctl, ts, n_rollouts=0)
    wrong = TestSet(conditions=(Condition(mean=(0.0, 5.0, 0.0), cov=((0.1, 0, 0), (0, 0.1, 0), (0, 0, 0))),),
                    source=(0,), spread=0.5, seed=0)
    with pytest.raises(ValueError, match="test_set.*3 state entries.*4"):
        evaluate_policy(task, ctl, wrong)
    with pytest.raises(ValueError, match="policy.*one policy per test distribution"):
        evaluate_policy(task, [ctl], ts)
    with pytest.raises(ValueError, match="policy.*distributions \\[1\\]"):
        evaluate_policy(task, {0: ctl}, ts)


def test_yardsticks_from_the_training_starts_match_the_spec(oracle):
    # spread 0: the test distributions are the training conditions; SPEC §10 (1000 rollouts):
    # optimum 256.5 / 225.1, 72 % success; noise-blind LQR 272.9 / 241.5, 0.1 %. The cost's
    # spread over rollouts is about 10, so 100 rollouts give a standard error near 1.
    task = Task()
    refs = reference_evaluations(task, make_test_set(task, n_dists=2, spread=0.0), n_rollouts=100, seed=2)
    orc, lqr = refs["oracle"], refs["lqr"]
    for ev, expected in ((orc, (256.5, 225.1)), (lqr, (272.9, 241.5))):
        for j in (0, 1):
            assert ev.cost_to_go[ev.distribution == j].mean() == pytest.approx(expected[j], rel=0.02)
    np.testing.assert_allclose(orc.trajectories.actions[0, 0], oracle.controller.mean(
        0, orc.trajectories.observations[0, 0]), atol=0.05)  # condition 0's controller is the known oracle
    assert 0.62 <= orc.summary()["success_rate"] <= 0.82 and lqr.summary()["success"] <= 4
    # the same noise for both: the oracle beats the LQR experiment by experiment on most of them
    assert np.mean(orc.cost_to_go < lqr.cost_to_go) > 0.9
    assert orc.summary()["action_var"] < 0.1 * lqr.summary()["action_var"]  # it stops amplifying ϖ


def test_yardsticks_on_spread_starts_are_re_solved_per_distribution():
    task = Task()
    ts = make_test_set(task, n_dists=2, spread=0.5, seed=4)
    refs = reference_evaluations(task, ts, n_rollouts=3, seed=0)
    assert refs["oracle"].summary()["cost_mean"] < refs["lqr"].summary()["cost_mean"]
    assert refs["oracle"].test_set == ts and refs["oracle"].n_experiments == 6


def test_figures(lqr_evaluations):
    _, _, _, evs = lqr_evaluations
    fig = plot_cost_boxplots(evs)
    assert isinstance(fig, Figure) and len(fig.axes) == 1
    assert [t.get_text() for t in fig.axes[0].get_xticklabels()] == ["lqr", "open loop"]
    lines = fig.axes[0].lines
    assert len(lines) == 2 * 8  # per box: box, median, 2 whiskers, 2 caps, fliers, mean
    flat = [ln.get_ydata() for ln in lines if len(set(ln.get_ydata())) == 1 and len(ln.get_ydata()) == 2]
    for ev in evs.values():  # a horizontal median line at each variant's median cost
        assert any(np.isclose(y[0], np.median(ev.cost_to_go)) for y in flat)
    fig = plot_state_statistics(evs)
    assert len(fig.axes) == 2 and all(len(ax.lines) == 2 * 2 for ax in fig.axes)
    assert all(len(ax.collections) == 2 * 2 for ax in fig.axes)  # the ± std bands
    fig = plot_action_density(evs, n_dists=5, n_rollouts=2)
    assert len(fig.axes) == 2 and all(len(ax.get_lines()) == 2 for ax in fig.axes)
    assert "(120 actions)" in fig.axes[0].get_legend().get_texts()[0].get_text()  # 2 starts × 2 rollouts × 30
    fig = plot_action_density(evs, n_dists=1, n_rollouts=3, steps=slice(1, None))
    assert "(87 actions)" in fig.axes[1].get_legend().get_texts()[1].get_text()  # 1 start × 3 rollouts × 29
    fig = plot_success({"lqr": [0.0, 0.01, 0.0], "EM": [0.6, 0.7, 0.65]})
    assert len(fig.axes) == 1 and len(fig.axes[0].patches) == 2
    fig = plot_success({"lqr": [[0.0, 0.0], [0.0, 0.1]], "EM": [[0.3, 0.6], [0.4, 0.7]]},
                       samples={"EM": [20, 40]})
    assert len(fig.axes) == 2 and len(fig.axes[1].containers) == 1
    assert fig.axes[0].patches[1].get_height() == pytest.approx(0.65)  # the bar is the last point's mean
    with pytest.raises(ValueError, match="successes\\['EM'\\]"):
        plot_success({"EM": [[0.3, 0.6]]}, samples={"EM": [20, 40, 60]})
    with pytest.raises(ValueError, match="evaluations"):
        plot_cost_boxplots({})


def test_success_test_follows_the_task_target():
    moved = Task().replace(cost__x_target=[4.0, 19.0, 0.0, 0.0])
    assert SuccessTest.for_task(moved).position_center == (4.0, 19.0)
    ev = evaluate_policy(moved, LinearGaussianController(F=np.zeros((30, 2, 4)), e=np.zeros((30, 2)),
                                                         chol=np.broadcast_to(0.01 * np.eye(2), (30, 2, 2))),
                         make_test_set(moved, n_dists=1), n_rollouts=2, seed=0)
    np.testing.assert_allclose(ev.final_distance, np.linalg.norm(ev.final_position - [4.0, 19.0], axis=1))
