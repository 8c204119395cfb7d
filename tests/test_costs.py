"""QuadraticCost values and derivatives against direct formulas and finite differences; the cost-channel names."""

import math

import numpy as np
import pytest

from emgps_casadi.costs import COST_CHANNELS, QuadraticCost, check_cost_channel


def make_cost():
    return QuadraticCost(np.diag([1.0, 1.0, 0.0, 0.0]), 5e-5 * np.eye(2), [5.0, 20.0, 0.0, 0.0], [0.0, 0.0])


def test_values():
    cost = make_cost()
    x, u = np.array([0.0, 5.0, 1.0, 1.0]), np.array([10.0, 20.0])
    Y = 25 + 225 + 5e-5 * (100 + 400)
    assert cost.value(x, u) == pytest.approx(Y)
    X = np.stack([x, x]), np.stack([u, u])
    np.testing.assert_allclose(cost.value(*X), [Y, Y])


def test_derivatives_against_finite_differences():
    cost = make_cost()
    rng = np.random.default_rng(0)
    x, u = np.array([4.0, 18.0, 0.3, -0.2]) + 0.1 * rng.normal(size=4), rng.normal(size=2)
    f, d = cost.value, cost.derivatives(x, u)
    z = np.concatenate([x, u])
    h = 1e-5

    def fz(z):
        return float(f(z[:4], z[4:]))

    grad = np.array([(fz(z + h * e) - fz(z - h * e)) / (2 * h) for e in np.eye(6)])
    hess = np.array(
        [[(fz(z + h * a + h * b) - fz(z + h * a - h * b) - fz(z - h * a + h * b) + fz(z - h * a - h * b)) / (4 * h * h) for b in np.eye(6)] for a in np.eye(6)]
    )
    np.testing.assert_allclose(np.concatenate(d[:2]), grad, rtol=1e-6, atol=1e-8)
    np.testing.assert_allclose(d[2], hess[:4, :4], rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(d[3], hess[4:, 4:], rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(d[4], hess[4:, :4], rtol=1e-4, atol=1e-6)


@pytest.mark.parametrize(
    "Qx, Qu, match",
    [
        (np.diag([1.0, -1.0, 0, 0]), np.eye(2), "Qx must be positive semidefinite"),
        (np.eye(4), np.diag([1.0, 0.0]), "Qu must be positive definite"),
        (np.array([[1.0, 1, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]), np.eye(2), "Qx must be symmetric"),
    ],
)
def test_validation(Qx, Qu, match):
    with pytest.raises(ValueError, match=match):
        QuadraticCost(Qx, Qu, np.zeros(4), np.zeros(2))


def test_cost_channel_names():
    """Every name in COST_CHANNELS is the transform SPEC §1 gives it, and nothing else is accepted.

    The closed forms are written here per scalar: ``linear`` is ``y = -β·Y``, ``exp`` is
    ``y = exp(-β·Y)`` (paper eq. 4). A name with no closed form here (a channel added to the
    vocabulary without its transform) fails the lookup.
    """
    from emgps_casadi.dynamics import DynamicsSettings, cost_channel_values
    from emgps_casadi.em.observations import zero_cost_value

    closed_form = {"linear": lambda Y, beta: -beta * Y, "exp": lambda Y, beta: math.exp(-beta * Y)}
    Y, beta = [0.0, 3.0, 250.0, 1e4], 0.02
    for name in COST_CHANNELS:
        assert check_cost_channel(name) == name
        expect = [closed_form[name](v, beta) for v in Y]
        np.testing.assert_allclose(cost_channel_values(np.array(Y), name, beta), expect, rtol=1e-15, atol=0)
        assert zero_cost_value(name) == closed_form[name](0.0, beta)
        assert DynamicsSettings(0.05, cost_channel=name).cost_channel == name
    for name in closed_form:
        assert name in COST_CHANNELS
    for bad in ("log", "Linear", ""):
        with pytest.raises(ValueError, match=r"cost_channel: unknown value .* \(choose from linear, exp\)"):
            check_cost_channel(bad)
        with pytest.raises(ValueError, match="cost_channel"):
            cost_channel_values(np.array(Y), bad, beta)
