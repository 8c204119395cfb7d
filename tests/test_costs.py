"""QuadraticCost values and derivatives against direct formulas and finite differences; the cost-channel names."""

import numpy as np
import pytest

from emgps_casadi.costs import COST_CHANNELS, QuadraticCost, check_cost_channel


def make_cost():
    return QuadraticCost(np.diag([1.0, 1.0, 0.0, 0.0]), 5e-5 * np.eye(2), [5.0, 20.0, 0.0, 0.0], [0.0, 0.0])


def test_values():
    cost = make_cost()
    x, u = np.array([0.0, 5.0, 1.0, 1.0]), np.array([10.0, 20.0])
    Y = 25 + 225 + 5e-5 * (100 + 400)
    assert cost.Y(x, u) == pytest.approx(Y)
    X = np.stack([x, x]), np.stack([u, u])
    np.testing.assert_allclose(cost.Y(*X), [Y, Y])


def test_derivatives_against_finite_differences():
    cost = make_cost()
    rng = np.random.default_rng(0)
    x, u = np.array([4.0, 18.0, 0.3, -0.2]) + 0.1 * rng.normal(size=4), rng.normal(size=2)
    f, d = cost.Y, cost.derivatives(x, u)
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
    assert COST_CHANNELS == ("linear", "exp")
    for name in COST_CHANNELS:
        assert check_cost_channel(name) == name
    with pytest.raises(ValueError, match=r"cost_channel: unknown value 'log' \(choose from linear, exp\)"):
        check_cost_channel("log")
