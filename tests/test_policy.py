"""Policy learning (SPEC §9): the network policy, the precision-weighted fit, Σ^L and Theorem 1."""

import json

import numpy as np
import pytest
import torch

from emgps_casadi import LinearGaussianController, Trajectories
from emgps_casadi.policy import (
    GaussianMLPPolicy,
    PolicyLearner,
    PolicySettings,
    PolicyTargets,
    policy_covariance,
    precision_weighted_loss,
    targets_from_controllers,
    theorem1_bound,
)

# Small budgets keep the module fast; the full schedules are measured in benchmarks/bench_policy.py.
QUICK = dict(epochs=15, batches_per_epoch=20, validation_fraction=0.0)  # the fit of the training objective alone


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    """The networks are tiny: one torch thread is faster, and deterministic whatever the machine."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


# -- helpers --------------------------------------------------------------------------------------
def random_spd(rng, n, lead=(), scale=1.0):
    """Return random SPD matrices of shape lead + (n, n), eigenvalues in [0.1, 2]·scale."""
    A = rng.normal(size=lead + (n, n))
    Q, _ = np.linalg.qr(A)
    lam = scale * rng.uniform(0.1, 2.0, size=lead + (n,))
    return np.einsum("...ij,...j,...kj->...ik", Q, lam, Q)


def linear_system(dt=0.1):
    """A 2-D double integrator with an offset: x = [p, v], u = acceleration."""
    I2, Z2 = np.eye(2), np.zeros((2, 2))
    A = np.block([[I2, dt * I2], [Z2, I2]])
    B = np.vstack([0.5 * dt**2 * I2, dt * I2])
    c = np.array([0.0, -0.5 * dt**2, 0.0, -dt])  # gravity-like drift
    return A, B, c


def tracking_controller(K, scale=1.0, variance=0.2):
    """A time-varying PD controller towards [5, 8] whose gains fall over the horizon."""
    g = scale * np.linspace(3.0, 0.5, K)
    F = np.zeros((K, 2, 4))
    F[:, 0, 0] = F[:, 1, 1] = -g
    F[:, 0, 2] = F[:, 1, 3] = -0.8 * np.sqrt(g)
    e = np.stack([5 * g, 8 * g + 1.0], axis=1)
    return LinearGaussianController.constant(K, 4, 2, variance=variance).with_params(F=F, e=e)


def linear_rollouts(controllers, starts, n, K, seed, obs_std=0.05, start_std=0.1):
    """Return Trajectories of each controller on :func:`linear_system` from its start, ``n`` each."""
    A, B, c = linear_system()
    rng = np.random.default_rng(seed)
    xs, os_, us, cond = [], [], [], []
    for ci, (ctrl, s) in enumerate(zip(controllers, starts)):
        for _ in range(n):
            x = np.asarray(s, float) + start_std * rng.normal(size=4) * np.array([1, 1, 0, 0])
            X, O, U = [x], [x + obs_std * rng.normal(size=4)], []
            for k in range(K):
                u = ctrl.act(k, O[-1], rng)
                x = A @ x + B @ u + c
                X.append(x)
                O.append(x + obs_std * rng.normal(size=4))
                U.append(u)
            xs.append(X)
            os_.append(O)
            us.append(U)
            cond.append(ci)
    N = len(xs)
    return Trajectories(
        states=np.array(xs),
        observations=np.array(os_),
        actions=np.array(us),
        costs=np.zeros((N, K)),
        observed_costs=np.ones((N, K)),
        condition=np.array(cond),
    )


def small_targets(seed=0, n=200, nx=3, nu=2, K=5):
    rng = np.random.default_rng(seed)
    X = rng.normal(size=(n, nx))
    M = np.tanh(X @ rng.normal(size=(nx, nu)))
    P = random_spd(rng, nu, (n,))
    k = rng.integers(0, K, size=n)
    return X, M, P, k


# -- the network policy ---------------------------------------------------------------------------
def test_policy_defaults_and_sampling():
    pol = GaussianMLPPolicy(nx=4, nu=2, horizon=30)
    lin = [m for m in pol.network if isinstance(m, torch.nn.Linear)]
    assert [(m.in_features, m.out_features) for m in lin] == [(4, 42), (42, 42), (42, 2)]
    assert sum(isinstance(m, torch.nn.ReLU) for m in pol.network) == 2
    obs = np.random.default_rng(0).normal(size=(7, 5, 4))
    assert pol.mean(obs).shape == (7, 5, 2)
    np.testing.assert_allclose(pol.cov, np.broadcast_to(0.1 * np.eye(2), (30, 2, 2)))
    # act draws N(μ^L(obs), Σ^L_k): check the sample moments at one step
    pol.set_variance(np.tile([[0.5, 2.0]], (30, 1)))
    rng = np.random.default_rng(1)
    x = np.array([0.3, -1.0, 0.2, 0.0])
    draws = np.array([pol(3, x, rng) for _ in range(4000)])
    np.testing.assert_allclose(draws.mean(0), pol.mean(x), atol=0.07)
    np.testing.assert_allclose(draws.var(0), [0.5, 2.0], rtol=0.08)
    with pytest.raises(ValueError, match="k must lie"):
        pol.act(30, x, rng)
    with pytest.raises(ValueError, match="activation"):
        GaussianMLPPolicy(4, 2, 30, activation="sigmoidish")


def test_policy_runs_in_sample_rollouts():
    from emgps_casadi import sample_rollouts
    from emgps_casadi.envs import PointMass

    env = PointMass()
    pol = GaussianMLPPolicy(nx=4, nu=2, horizon=env.horizon)

    def numpy_mean(obs):
        """The network's forward pass written out in NumPy: standardise, then Linear/ReLU layers."""
        h = (obs - pol.input_mean.numpy()) * pol.input_scale.numpy()
        for layer in pol.network:
            if isinstance(layer, torch.nn.Linear):
                h = h @ layer.weight.detach().numpy().T + layer.bias.detach().numpy()
            else:
                assert isinstance(layer, torch.nn.ReLU), layer
                h = np.maximum(h, 0.0)
        return h

    # Without exploration noise to speak of, each action is μ^L of the measurement the policy saw.
    pol.set_variance(np.full((env.horizon, 2), 1e-24))
    tr = sample_rollouts(env, pol, [0, 1], 2, seed=0)
    assert tr.actions.shape == (4, env.horizon, 2)
    np.testing.assert_allclose(tr.actions, numpy_mean(tr.observations[:, :-1]), rtol=1e-10, atol=1e-10)
    assert np.abs(tr.observations - tr.states).max() > 0  # the measurement, not the true state
    # With Σ^L_k spanning four decades over the steps, (u - μ^L(x̃_k)) / sqrt(Σ^L_k) is N(0, 1)
    # only if step k's own variance is the one drawn from. Each half of the horizon holds 1200
    # draws: sd 0.03 of the mean, 0.04 of the variance.
    variance = np.repeat(np.geomspace(1e-2, 1e2, env.horizon)[:, None], 2, axis=1)
    pol.set_variance(variance)
    tr = sample_rollouts(env, pol, [0, 1], 20, seed=0)
    z = (tr.actions - numpy_mean(tr.observations[:, :-1])) / np.sqrt(variance)
    for half in (z[:, : env.horizon // 2], z[:, env.horizon // 2 :]):
        assert abs(half.mean()) < 0.15, half.mean()
        assert half.var() == pytest.approx(1.0, abs=0.15), half.var()
    assert abs(np.corrcoef(z[..., 0].ravel(), z[..., 1].ravel())[0, 1]) < 0.1  # Σ^L_k is diagonal


@pytest.mark.parametrize("activation", ["relu", "tanh", "gelu"])
def test_mean_equals_the_torch_forward_pass_and_follows_every_weight_update(activation):
    """``mean`` (NumPy for relu and tanh, torch for the rest) against ``mean_tensor``, also after the
    weights, the standardisation and the whole state change in place."""
    policy = GaussianMLPPolicy(4, 2, 5, activation=activation, seed=3, step_input=True)
    rng = np.random.default_rng(0)
    obs, k = rng.normal(size=(7, 4)), rng.integers(0, 5, size=7)

    def torch_mean():
        with torch.no_grad():
            return policy.mean_tensor(torch.as_tensor(policy.features(obs, k))).numpy()

    np.testing.assert_allclose(policy.mean(obs, k), torch_mean(), rtol=1e-12, atol=1e-14)
    assert policy.mean(obs[0], int(k[0])) == pytest.approx(torch_mean()[0], rel=1e-12)
    before = policy.mean(obs, k)
    opt = torch.optim.SGD(policy.parameters(), lr=0.5)
    loss = policy.mean_tensor(torch.as_tensor(policy.features(obs, k))).square().sum()
    loss.backward()
    opt.step()  # in place
    assert np.abs(policy.mean(obs, k) - before).max() > 1e-3
    np.testing.assert_allclose(policy.mean(obs, k), torch_mean(), rtol=1e-12, atol=1e-14)
    policy.freeze_standardisation(policy.features(obs, k))
    np.testing.assert_allclose(policy.mean(obs, k), torch_mean(), rtol=1e-12, atol=1e-14)
    other = GaussianMLPPolicy(4, 2, 5, activation=activation, seed=4, step_input=True)
    policy.load_state_dict(other.state_dict())
    np.testing.assert_allclose(policy.mean(obs, k), other.mean(obs, k), rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(policy.mean(obs, k), torch_mean(), rtol=1e-12, atol=1e-14)


def test_save_load_round_trips_exactly(tmp_path):
    X, M, P, k = small_targets()
    learner = PolicyLearner(5, PolicySettings(hidden_sizes=(8, 6), activation="tanh", epochs=3)).fit(X, M, P, k)
    pol = learner.policy_
    path = tmp_path / "policy.pt"
    pol.save(path)
    meta = json.loads((tmp_path / "policy.json").read_text())
    assert meta["hidden_sizes"] == [8, 6] and meta["activation"] == "tanh"
    back = GaussianMLPPolicy.load(path)
    a, b = pol.state_dict(), back.state_dict()
    assert a.keys() == b.keys()
    for key in a:
        assert torch.equal(a[key], b[key]), key
    assert back.standardisation_frozen
    np.testing.assert_array_equal(back.mean(X), pol.mean(X))
    np.testing.assert_array_equal(back.cov, pol.cov)
    r1, r2 = np.random.default_rng(5), np.random.default_rng(5)
    np.testing.assert_array_equal(pol(2, X[0], r1), back(2, X[0], r2))
    assert not list(tmp_path.glob("*.tmp"))


# -- training targets -----------------------------------------------------------------------------
def test_targets_from_controllers_are_the_controllers_means_and_precisions():
    K = 6
    ctrls = [tracking_controller(K), tracking_controller(K, scale=1.3, variance=0.5)]
    rng = np.random.default_rng(3)
    cov = random_spd(rng, 2, (K,))
    ctrls[1] = LinearGaussianController.from_covariance(ctrls[1].F, ctrls[1].e, cov)
    tr = linear_rollouts(ctrls, [[0, 0, 0, 0], [1, 0, 0, 0]], 3, K, seed=0)
    t = targets_from_controllers(tr, ctrls)
    assert t.states.shape == (6 * K, 4) and t.precisions.shape == (6 * K, 2, 2)
    for row in (0, 7, 4 * K + 5):
        n, k = divmod(row, K)
        c = tr.condition[n]
        np.testing.assert_array_equal(t.states[row], tr.observations[n, k])
        np.testing.assert_allclose(t.means[row], ctrls[c].F[k] @ tr.observations[n, k] + ctrls[c].e[k])
        np.testing.assert_allclose(t.precisions[row] @ ctrls[c].cov[k], np.eye(2), atol=1e-12)
        assert (t.step_index[row], t.condition_index[row]) == (k, c)
    true = targets_from_controllers(tr, ctrls, inputs="states")
    np.testing.assert_array_equal(true.states[7], tr.states[1, 1])
    both = PolicyTargets.concatenate([t, true])
    assert both.states.shape == (12 * K, 4)
    with pytest.raises(ValueError, match="inputs"):
        targets_from_controllers(tr, ctrls, inputs="latent")


# -- learning -------------------------------------------------------------------------------------
def test_learns_a_time_varying_linear_controller_from_its_rollouts():
    K = 15
    ctrl = [tracking_controller(K), tracking_controller(K, scale=1.2)]
    starts = [[0.0, 0.0, 0.0, 0.0], [1.5, -0.5, 0.0, 0.0]]
    train = linear_rollouts(ctrl, starts, 12, K, seed=0)
    learner = PolicyLearner(K, PolicySettings(**QUICK)).fit(*targets_from_controllers(train, ctrl))
    assert learner.loss_history_[-1] < 0.01 * learner.loss_history_[0]
    # judged on fresh rollouts of the same controllers: the policy mean vs the controller mean
    test = targets_from_controllers(linear_rollouts(ctrl, starts, 5, K, seed=1), ctrl)
    rms = lambda a: np.sqrt(np.mean(a**2))  # noqa: E731
    scale = rms(test.means - test.means.mean(0))
    err = rms(learner.predict(test.states) - test.means)
    assert err < 0.03 * scale
    # it learned the time variation: the best time-invariant affine map does far worse
    Z = np.c_[test.states, np.ones(len(test.states))]
    affine = rms(Z @ np.linalg.lstsq(Z, test.means, rcond=None)[0] - test.means)
    assert err < 0.3 * affine


def test_precision_weighting_pulls_the_fit_towards_the_confident_targets():
    """Two controllers disagree at the same states; the minimiser is the precision-weighted mean."""
    rng = np.random.default_rng(0)
    n = 60
    X = np.repeat(rng.normal(size=(n, 3)), 2, axis=0)
    mu = np.tile([[1.0, 0.0], [-1.0, 2.0]], (n, 1))
    P1 = np.array([[50.0, 10.0], [10.0, 4.0]])
    P2 = np.array([[1.0, 0.0], [0.0, 30.0]])
    P = np.tile(np.stack([P1, P2]), (n, 1, 1))
    k = np.zeros(2 * n, dtype=int)
    expected = np.linalg.solve(P1 + P2, P1 @ mu[0] + P2 @ mu[1])  # argmin of Σ (m-μ)ᵀP(m-μ)
    settings = PolicySettings(weight_decay=0.0, **QUICK)
    weighted = PolicyLearner(1, settings).fit(X, mu, P, k).predict(X)
    plain = PolicyLearner(1, settings).fit(X, mu, np.broadcast_to(np.eye(2), P.shape), k).predict(X)
    np.testing.assert_allclose(weighted, np.broadcast_to(expected, weighted.shape), atol=0.02)
    np.testing.assert_allclose(plain, np.broadcast_to([0.0, 1.0], plain.shape), atol=0.02)
    # the right way: each coordinate moves towards the target of the controller that is sure of it
    assert np.all(weighted[:, 0] > plain[:, 0] + 0.5) and np.all(weighted[:, 1] > plain[:, 1] + 0.5)


def test_loss_is_the_precision_weighted_mean_term():
    X, M, P, k = small_targets(seed=4, n=30)
    pol = GaussianMLPPolicy(3, 2, 5, hidden_sizes=(5,))
    d = pol.mean(X) - M
    direct = 0.5 * np.mean([d[i] @ P[i] @ d[i] for i in range(len(d))])
    assert precision_weighted_loss(pol, X, M, P) == pytest.approx(direct, rel=1e-12)
    w = np.linspace(0.5, 2.0, len(d))
    direct_w = 0.5 * np.mean([w[i] * d[i] @ P[i] @ d[i] for i in range(len(d))])
    assert precision_weighted_loss(pol, X, M, P, w) == pytest.approx(direct_w, rel=1e-12)


@pytest.mark.parametrize("schedule", ["default", "paper"])
def test_seeding_gives_identical_results(schedule):
    X, M, P, k = small_targets(seed=1)
    budget = dict(epochs=4, batches_per_epoch=5)

    def run(seed):
        return PolicyLearner(5, PolicySettings(schedule=schedule, seed=seed, **budget)).fit(X, M, P, k)

    state = torch.random.get_rng_state()
    a, b, c = run(7), run(7), run(8)
    assert torch.equal(state, torch.random.get_rng_state()), "training must not use torch's global RNG"
    np.testing.assert_array_equal(a.loss_history_, b.loss_history_)
    for key, val in a.policy_.state_dict().items():
        assert torch.equal(val, b.policy_.state_dict()[key]), key
    assert not np.array_equal(a.predict(X), c.predict(X))
    assert a.loss_history_[-1] < a.loss_history_[0]


def test_data_accumulates_and_standardisation_freezes():
    X, M, P, k = small_targets(seed=2, n=80)
    learner = PolicyLearner(5, PolicySettings(epochs=2, batches_per_epoch=5, validation_fraction=0.0))
    learner.fit(X, M, P, k)
    mean0 = learner.policy_.input_mean.clone()
    np.testing.assert_allclose(mean0.numpy(), X.mean(0))
    np.testing.assert_allclose(learner.policy_.input_scale.numpy(), 1 / X.std(0))
    learner.fit(X + 10.0, M, P, k)
    assert learner.n_samples_ == 160 and len(learner.history_) == 2
    assert torch.equal(learner.policy_.input_mean, mean0)
    assert learner.training_data()[0].shape == (160, 3)
    alone = PolicyLearner(5, PolicySettings(epochs=2, batches_per_epoch=5, accumulate=False, validation_fraction=0.0))
    alone.fit(X, M, P, k).fit(X + 10.0, M, P, k)
    assert alone.n_samples_ == 80


def test_held_out_rollouts_stop_the_fit_at_its_best_epoch_and_stay_out():
    """validation_fraction: whole rollouts held out; the fit ends at the epoch of their lowest loss."""
    from emgps_casadi.policy.learner import rollout_groups

    K = 15
    ctrl = [tracking_controller(K), tracking_controller(K, scale=1.2)]
    starts = [[0.0, 0.0, 0.0, 0.0], [1.5, -0.5, 0.0, 0.0]]
    pairs = targets_from_controllers(linear_rollouts(ctrl, starts, 10, K, seed=0), ctrl)  # 20 rollouts
    np.testing.assert_array_equal(rollout_groups(pairs.step_index), np.repeat(np.arange(20), K))
    learner = PolicyLearner(K, PolicySettings(epochs=40, batches_per_epoch=5, validation_fraction=0.2))
    learner.fit(*pairs)
    rec = learner.history_[-1]
    assert rec.n_validation == 4 * K and learner.n_samples_ == 16 * K  # 4 whole rollouts out of 20
    held = ~np.isin(np.arange(len(pairs.states)), [np.flatnonzero(np.all(pairs.states == x, axis=1))[0]
                                                   for x in learner.training_data()[0]])
    assert held.sum() == 4 * K and len(set(rollout_groups(pairs.step_index)[held])) == 4
    # the held-out loss, computed independently, is the one recorded: the lowest the fit reached
    loss = precision_weighted_loss(learner.policy_, pairs.states[held], pairs.means[held],
                                   pairs.precisions[held], step_index=pairs.step_index[held])
    assert rec.validation_loss == pytest.approx(loss, rel=1e-9)
    untrained = PolicyLearner(K, PolicySettings(epochs=1, batches_per_epoch=1, learning_rate=1e-12,
                                                validation_fraction=0.2)).fit(*pairs)
    assert rec.validation_loss < 0.05 * untrained.history_[-1].validation_loss
    # a later fit adds its own held-out rollouts; the earlier ones stay out
    learner.fit(*targets_from_controllers(linear_rollouts(ctrl, starts, 10, K, seed=5), ctrl))
    assert learner.n_samples_ == 32 * K and learner.history_[-1].n_validation == 8 * K
    # too few rollouts to hold any out: the training objective alone (10 rollouts is the least)
    few = targets_from_controllers(linear_rollouts(ctrl, starts, 4, K, seed=2), ctrl)
    assert PolicyLearner(K, PolicySettings(epochs=2, validation_fraction=0.2)).fit(*few).history_[-1].n_validation == 0
    with pytest.raises(ValueError, match=r"validation_fraction must be a number in \[0, 0.5\]"):
        PolicySettings(validation_fraction=0.7)


def test_early_stopping_ends_the_fit():
    X, M, P, k = small_targets(seed=3)
    learner = PolicyLearner(5, PolicySettings(epochs=500, batches_per_epoch=20, tolerance=1e-3)).fit(X, M, P, k)
    assert learner.n_epochs_ < 500 and learner.history_[-1].stopped_early
    assert learner.loss_history_[-2] - learner.loss_history_[-1] <= 1e-3 * learner.loss_history_[-1]


# -- Σ^L (SPEC §9 eq. 22) ---------------------------------------------------------------------------
@pytest.mark.parametrize("rule", ["paper", "gps"])
def test_policy_covariance_equals_a_direct_computation(rule):
    rng = np.random.default_rng(6)
    C, K, nu = 3, 4, 2
    S = random_spd(rng, nu, (C, K))
    direct = np.zeros((K, nu, nu))
    for k in range(K):
        if rule == "paper":  # inverse of the averaged diagonal precisions 1/Σ̂_qq
            direct[k] = np.diag(1.0 / np.mean([1.0 / np.diag(S[c, k]) for c in range(C)], axis=0))
        else:  # GPS: inverse of the diagonal of the averaged full precisions
            direct[k] = np.diag(1.0 / np.diag(np.mean([np.linalg.inv(S[c, k]) for c in range(C)], axis=0)))
    np.testing.assert_allclose(policy_covariance(S, rule), direct, rtol=1e-12)

    # the learner sets the same Σ^L_k from per-sample precisions, with unequal counts per condition
    counts = [5, 1, 3]
    rows = [(c, k) for c in range(C) for k in range(K) for _ in range(counts[c])]
    cs, ks = np.array(rows).T
    n = len(rows)
    P = np.linalg.inv(S[cs, ks])
    learner = PolicyLearner(K + 1, PolicySettings(covariance_rule=rule, epochs=1, batches_per_epoch=1))
    learner.fit(rng.normal(size=(n, 3)), rng.normal(size=(n, nu)), P, ks, condition_index=cs)
    np.testing.assert_allclose(learner.policy_.cov[:K], direct, rtol=1e-12)
    np.testing.assert_allclose(learner.policy_.cov[K], 0.1 * np.eye(nu))  # no data at step K: initial
    # a later fit without step 0 keeps its Σ^L_0
    keep = ks != 0
    learner.fit(rng.normal(size=(keep.sum(), 3)), rng.normal(size=(keep.sum(), nu)), 2 * P[keep], ks[keep])
    np.testing.assert_allclose(learner.policy_.cov[0], direct[0], rtol=1e-12)


def test_policy_covariance_rules_agree_on_diagonal_covariances():
    rng = np.random.default_rng(7)
    S = rng.uniform(0.1, 2.0, size=(2, 5, 3))[..., None] * np.eye(3)
    np.testing.assert_allclose(policy_covariance(S, "paper"), policy_covariance(S, "gps"), rtol=1e-12)
    # and with one condition the diagonal covariances come back unchanged
    np.testing.assert_allclose(policy_covariance(S[0]), S[0], rtol=1e-12)


# -- Theorem 1 ------------------------------------------------------------------------------------
def test_theorem1_holds_when_the_traces_decrease():
    rng = np.random.default_rng(8)
    for trial in range(200):
        C, K, nu = rng.integers(1, 4), rng.integers(1, 8), rng.integers(1, 4)
        S0 = random_spd(rng, nu, (C, K), scale=rng.uniform(0.1, 10))
        SI = random_spd(rng, nu, (C, K), scale=rng.uniform(0.1, 10))
        # rescale each condition so that Σ_k tr Σ̂^I ≤ Σ_k tr Σ̂^0 (SOC-EM Theorem VI.4)
        ratio = np.trace(S0, axis1=2, axis2=3).sum(1) / np.trace(SI, axis1=2, axis2=3).sum(1)
        SI *= (ratio * rng.uniform(0.05, 1.0, size=C))[:, None, None, None]
        for rule in ("paper", "gps"):
            b = theorem1_bound(None, S0, SI, rule=rule)
            assert b.trace_decreased
            assert b.lhs >= b.middle * (1 - 1e-12) and b.middle >= b.rhs * (1 - 1e-12)
            assert b.holds, (trial, b)


def test_theorem1_is_tight_and_matches_a_hand_computation():
    K, nu, C, s = 7, 2, 3, 0.4
    S = np.broadcast_to(s * np.eye(nu), (C, K, nu, nu))
    b = theorem1_bound(None, S, S)
    assert b.lhs == pytest.approx(K * nu / s) and b.rhs == pytest.approx(K * nu / s)  # equality
    rng = np.random.default_rng(9)
    SL = random_spd(rng, nu, (K,))
    S0 = random_spd(rng, nu, (C, K))
    b = theorem1_bound(SL, S0)
    assert b.lhs == pytest.approx(sum(np.trace(np.linalg.inv(SL[k])) for k in range(K)))
    assert b.rhs == pytest.approx(nu**2 * K**2 / C * sum(1 / sum(np.trace(S0[c, k]) for k in range(K)) for c in range(C)))
    assert b.middle is None and b.trace_decreased is None


def test_theorem1_needs_its_hypothesis():
    """Counterexamples: the bound fails when the traces grow, and under the reading Σ_k (tr Σ^L_k)⁻¹."""
    K, nu, C = 5, 2, 2
    S0 = np.broadcast_to(np.eye(nu), (C, K, nu, nu))
    grown = theorem1_bound(None, S0, 4 * S0)
    assert not grown.trace_decreased and not grown.holds
    assert grown.lhs == pytest.approx(K * nu / 4) and grown.rhs == pytest.approx(K * nu)
    same = theorem1_bound(None, S0, S0)
    other_reading = sum(1 / np.trace(S) for S in policy_covariance(S0))
    assert same.holds and other_reading == pytest.approx(K / 2) and K / 2 < same.rhs == pytest.approx(2 * K)


def test_theorem1_on_a_fitted_policy():
    rng = np.random.default_rng(10)
    K, C, nu = 4, 2, 2
    S0 = random_spd(rng, nu, (C, K))
    SI = 0.5 * S0
    rows = [(c, k) for c in range(C) for k in range(K) for _ in range(3)]
    cs, ks = np.array(rows).T
    learner = PolicyLearner(K, PolicySettings(epochs=1, batches_per_epoch=1))
    learner.fit(rng.normal(size=(len(rows), 3)), rng.normal(size=(len(rows), nu)), np.linalg.inv(SI[cs, ks]), ks, cs)
    b = theorem1_bound(learner.policy_.cov, S0, SI)
    assert b.holds and b.lhs == pytest.approx(theorem1_bound(None, S0, SI).lhs)


# -- settings and input errors --------------------------------------------------------------------
def test_settings_schedules_and_json_round_trip():
    paper = PolicySettings(schedule="paper").resolved_schedule()
    assert (paper.optimizer, paper.learning_rate, paper.epochs, paper.batches_per_epoch, paper.batch_size) == (
        "adam",
        1e-3,
        4000,
        50,
        25,
    )
    assert PolicySettings().weight_decay == 5e-3 and PolicySettings().hidden_sizes == (42, 42)
    assert PolicySettings(schedule="paper", epochs=3).resolved_schedule().epochs == 3
    s = PolicySettings(schedule="paper", hidden_sizes=(10, 11, 12), seed=4)
    assert PolicySettings.from_dict(json.loads(json.dumps(s.to_dict()))) == s
    with pytest.raises(ValueError, match="'fast'"):
        PolicySettings(schedule="fast")
    with pytest.raises(ValueError, match="optimizer"):
        PolicySettings(optimizer="sgd")
    with pytest.raises(ValueError, match="batch_size"):
        PolicySettings(schedule="paper", batch_size=0)
    with pytest.raises(ValueError, match="batch_size"):
        PolicySettings(schedule="default", batch_size=32)  # L-BFGS is full-batch


def _bad_inputs():
    X, M, P, k = small_targets(seed=5, n=10)
    nan_X = X.copy()
    nan_X[3, 1] = np.nan
    not_pd = P.copy()
    not_pd[2] = np.diag([1.0, -1.0])
    asym = P.copy()
    asym[4, 0, 1] += 1.0
    return {
        "states-shape": ((X[:, :, None], M, P, k), "states"),
        "states-nan": ((nan_X, M, P, k), "states"),
        "means-rows": ((X, M[:-1], P, k), "target_means"),
        "precisions-shape": ((X, M, P[:, :1], k), "target_precisions"),
        "precisions-not-pd": ((X, M, not_pd, k), "target_precisions"),
        "precisions-asymmetric": ((X, M, asym, k), "target_precisions"),
        "step-out-of-range": ((X, M, P, k + 5), "step_index"),
        "step-negative": ((X, M, P, k - 10), "step_index"),
        "step-shape": ((X, M, P, k[:-1]), "step_index"),
        "step-fractional": ((X, M, P, k + 0.5), "step_index"),
    }


@pytest.mark.parametrize("case", sorted(_bad_inputs()))
def test_fit_rejects_bad_inputs_naming_the_argument(case):
    args, name = _bad_inputs()[case]
    with pytest.raises(ValueError, match=name):
        PolicyLearner(5, PolicySettings(epochs=1, batches_per_epoch=1)).fit(*args)


def test_fit_rejects_changed_dimensions_and_bad_weights():
    X, M, P, k = small_targets(seed=5, n=10)
    learner = PolicyLearner(5, PolicySettings(epochs=1, batches_per_epoch=1)).fit(X, M, P, k)
    with pytest.raises(ValueError, match="nx, nu"):
        learner.fit(X[:, :2], M, P, k)
    with pytest.raises(ValueError, match="sample_weight"):
        learner.fit(X, M, P, k, sample_weight=-np.ones(10))
    with pytest.raises(ValueError, match="condition_index"):
        learner.fit(X, M, P, k, condition_index=np.zeros(3, dtype=int))


# -- the optional step input k/K (SPEC §9) ---------------------------------------------------------
def falling_gain_targets(K=30, n=20, seed=0):
    """Pairs μ_k = -g_k x̃ with gains falling 4.9 → 1.5 (step 10) → 0.6, x̃ ~ N(0, I) at every step."""
    gains = np.interp(np.arange(K), [0, 10, K - 1], [4.9, 1.5, 0.6])
    rng = np.random.default_rng(seed)
    X = rng.normal(size=(K * n, 2))
    k = np.repeat(np.arange(K), n)
    return X, -gains[k, None] * X, np.tile(np.eye(2), (K * n, 1, 1)), k


def test_step_input_fits_step_dependent_gains_that_a_plain_policy_cannot():
    K = 30
    X, M, P, k = falling_gain_targets(K)
    plain = PolicyLearner(K, PolicySettings(**QUICK)).fit(X, M, P, k)
    timed = PolicyLearner(K, PolicySettings(step_input=True, **QUICK)).fit(X, M, P, k)
    assert not plain.policy_.step_input and timed.policy_.step_input
    # x̃ has the same law at every step, so the best μ^L(x̃) is the average gain: its loss stays large
    assert timed.data_loss_ < 0.1 * plain.data_loss_
    assert timed.data_loss_ == pytest.approx(precision_weighted_loss(timed.policy_, X, M, P, step_index=k))
    # the standardisation covers the k/K column too
    np.testing.assert_allclose(timed.policy_.input_mean.numpy(), np.c_[X, k / K].mean(0))
    # a later fit trains on the accumulated pairs with their own steps
    X2, M2, P2, k2 = falling_gain_targets(K, n=5, seed=1)
    timed.fit(X2, M2, P2, k2)
    assert timed.n_samples_ == len(X) + len(X2)
    np.testing.assert_array_equal(timed.training_step_index(), np.r_[k, k2])
    assert timed.training_data()[0].shape == (len(X) + len(X2), 2)
    assert timed.data_loss_ < 0.1 * plain.data_loss_
    np.testing.assert_allclose(timed.predict(X2, k2), timed.policy_.mean(X2, k2))
    with pytest.raises(ValueError, match="pass k"):
        timed.predict(X2)
    # warm starts must agree on the input
    with pytest.raises(ValueError, match="step_input"):
        PolicyLearner(K, PolicySettings(**QUICK)).warm_start(timed.policy_)
    with pytest.raises(ValueError, match="step_input"):
        PolicyLearner(K, PolicySettings(step_input=True)).warm_start(plain.policy_)
    assert PolicyLearner(K, PolicySettings(step_input=True)).warm_start(timed.policy_).policy_ is timed.policy_
    s = PolicySettings(step_input=True, seed=3)
    assert PolicySettings.from_dict(json.loads(json.dumps(s.to_dict()))) == s
    with pytest.raises(ValueError, match="step_input"):
        PolicySettings(step_input="yes")


def test_step_input_features_mean_and_act_shapes():
    K = 10
    pol = GaussianMLPPolicy(nx=4, nu=2, horizon=K, step_input=True)
    lin = [m for m in pol.network if isinstance(m, torch.nn.Linear)]
    assert lin[0].in_features == 5 and pol.nx == 4 and pol.n_inputs == 5
    assert pol.input_mean.shape == (5,) and pol.input_scale.shape == (5,)
    obs = np.random.default_rng(0).normal(size=(7, 3, 4))
    z = pol.features(obs, 4)
    assert z.shape == (7, 3, 5)
    np.testing.assert_array_equal(z[..., :4], obs)
    np.testing.assert_allclose(z[..., 4], 0.4)
    z = pol.features(obs, np.arange(3))  # broadcasts against obs.shape[:-1] = (7, 3)
    np.testing.assert_allclose(z[0, :, 4], np.arange(3) / K)
    assert pol.mean(obs, np.arange(3)).shape == (7, 3, 2)
    assert pol.mean(obs[0, 0], 9).shape == (2,)
    assert not np.allclose(pol.mean(obs[0, 0], 0), pol.mean(obs[0, 0], 9))
    rng1, rng2 = np.random.default_rng(1), np.random.default_rng(1)
    a = pol.act(3, obs[0, 0], rng1)
    assert a.shape == (2,)
    np.testing.assert_allclose(
        a, pol.mean(obs[0, 0], 3) + rng2.standard_normal(2) * np.sqrt(pol.variance[3].numpy())
    )
    with pytest.raises(ValueError, match="this policy takes the step index k as an input; pass k"):
        pol.mean(obs)
    with pytest.raises(ValueError, match="step_index"):
        precision_weighted_loss(pol, obs[0], np.zeros((3, 2)), np.tile(np.eye(2), (3, 1, 1)))
    for bad in (K, -1, 1.5, np.arange(4)):
        with pytest.raises(ValueError, match="k "):
            pol.features(obs, bad)
    with pytest.raises(ValueError, match="obs"):
        pol.features(obs[..., :3], 0)
    with pytest.raises(ValueError, match="inputs"):
        pol.freeze_standardisation(obs)  # wants network inputs, nx + 1 entries
    # a plain policy takes k and ignores it
    plain = GaussianMLPPolicy(nx=4, nu=2, horizon=K)
    np.testing.assert_array_equal(plain.features(obs, 3), obs)
    np.testing.assert_array_equal(plain.mean(obs, 3), plain.mean(obs))


def test_step_input_policy_save_load_round_trip(tmp_path):
    K = 30
    X, M, P, k = falling_gain_targets(K, n=4)
    pol = PolicyLearner(K, PolicySettings(step_input=True, hidden_sizes=(8,), epochs=2)).fit(X, M, P, k).policy_
    path = tmp_path / "policy.pt"
    pol.save(path)
    assert json.loads((tmp_path / "policy.json").read_text())["step_input"] is True
    back = GaussianMLPPolicy.load(path)
    assert back.step_input and back.standardisation_frozen
    for key, val in pol.state_dict().items():
        assert torch.equal(val, back.state_dict()[key]), key
    np.testing.assert_array_equal(back.mean(X, k), pol.mean(X, k))
    r1, r2 = np.random.default_rng(5), np.random.default_rng(5)
    np.testing.assert_array_equal(pol(7, X[0], r1), back(7, X[0], r2))


def test_metadata_without_step_input_loads_as_a_plain_policy(tmp_path):
    X, M, P, k = small_targets(n=40)
    pol = PolicyLearner(5, PolicySettings(hidden_sizes=(6,), epochs=2)).fit(X, M, P, k).policy_
    path = tmp_path / "old.pt"
    pol.save(path)
    meta_path = tmp_path / "old.json"
    meta = json.loads(meta_path.read_text())
    del meta["step_input"]  # as written before the option existed
    meta_path.write_text(json.dumps(meta))
    back = GaussianMLPPolicy.load(path)
    assert not back.step_input and back.n_inputs == 3
    np.testing.assert_array_equal(back.mean(X), pol.mean(X))
    # and a step-input policy cannot be loaded into a plain one's tensors by mistake
    meta["step_input"] = True
    meta_path.write_text(json.dumps(meta))
    with pytest.raises(ValueError):
        GaussianMLPPolicy.load(path)
