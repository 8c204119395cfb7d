"""The mean action held inside the action bounds (em/action_box.py), against a direct simulation of the clipped mean."""

import numpy as np
import pytest

from emgps_casadi.controllers import LinearGaussianController
from emgps_casadi.em import EMSettings
from emgps_casadi.em.action_box import clamp_to_action_bounds
from emgps_casadi.errors import UsageError
from emgps_casadi.inference import TVLGModel

K, NX, NU = 12, 3, 2
LOW, HIGH = np.array([-1.0, -0.5]), np.array([1.0, 0.5])


def model(seed=0) -> TVLGModel:
    rng = np.random.default_rng(seed)
    Ad = np.eye(NX) + 0.1 * rng.standard_normal((K, NX, NX))
    Bd = rng.standard_normal((K, NX, NU))
    return TVLGModel(Ad, Bd, np.zeros((K, 1, NX)), np.zeros((K, 1, NU)), 0.1 * rng.standard_normal((K, NX)),
                     np.zeros((K, 1)), np.tile(np.eye(NX + 1), (K, 1, 1)), rng.standard_normal(NX), np.eye(NX))


def controller(scale: float, seed=1) -> LinearGaussianController:
    rng = np.random.default_rng(seed)
    return LinearGaussianController(0.3 * rng.standard_normal((K, NU, NX)), scale * rng.standard_normal((K, NU)),
                                    np.tile(0.2 * np.eye(NU), (K, 1, 1)))


def mean_actions(ctl, m, clip: bool):
    """The closed loop's mean actions along the model's mean states, the actions clipped or not."""
    x, out = m.x1_mean.copy(), []
    for k in range(K):
        u = ctl.F[k] @ x + ctl.e[k]
        u = np.clip(u, LOW, HIGH) if clip else u
        out.append(u)
        x = m.Ad[k] @ x + m.Bd[k] @ u + m.cd[k]
    return np.array(out)


def test_the_clamped_controller_follows_the_clipped_mean_and_drops_the_gains_it_clamps():
    m, ctl = model(), controller(3.0)
    new, clamped = clamp_to_action_bounds(ctl, m, LOW, HIGH)
    clipped = mean_actions(ctl, m, clip=True)
    assert 0 < clamped < K * NU  # some components held, some free
    # unclipped, the new controller's mean actions are the old one's clipped ones, inside the bounds
    np.testing.assert_allclose(mean_actions(new, m, clip=False), clipped, rtol=0, atol=1e-12)
    assert np.all(mean_actions(new, m, clip=False) <= HIGH + 1e-12) and np.all(mean_actions(new, m, clip=False) >= LOW - 1e-12)
    # each clamped (step, component): its gains zeroed and its feed-forward at the bound; the rest and Σ kept
    at_bound = (np.abs(new.e - LOW) < 1e-15) | (np.abs(new.e - HIGH) < 1e-15)
    held = np.all(new.F == 0.0, axis=2) & at_bound
    assert held.sum() == clamped
    np.testing.assert_array_equal(new.F[~held], ctl.F[~held])
    np.testing.assert_array_equal(new.e[~held], ctl.e[~held])
    np.testing.assert_array_equal(new.chol, ctl.chol)


def test_a_controller_inside_the_bounds_is_returned_as_is():
    m, ctl = model(), controller(0.0)
    ctl = ctl.with_params(F=0.0 * ctl.F)
    new, clamped = clamp_to_action_bounds(ctl, m, LOW, HIGH)
    assert clamped == 0 and new is ctl


def test_bad_bounds_and_shapes_are_refused():
    m, ctl = model(), controller(1.0)
    with pytest.raises(UsageError, match="low < high"):
        clamp_to_action_bounds(ctl, m, HIGH, LOW)
    with pytest.raises(UsageError, match="does not match"):
        clamp_to_action_bounds(LinearGaussianController(np.zeros((K, NU, NX + 1)), np.zeros((K, NU)),
                                                        np.tile(np.eye(NU), (K, 1, 1))), m, LOW, HIGH)
    with pytest.raises(UsageError, match="clamp_to_action_bounds"):
        EMSettings(clamp_to_action_bounds="yes")
