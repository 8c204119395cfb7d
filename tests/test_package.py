"""The public API: what ``import emgps_casadi`` provides, and the names the inference split keeps."""

import math
import subprocess
import sys

import numpy as np
import pytest

import emgps_casadi


def test_import_registers_the_env_without_casadi_or_torch():
    """In a fresh interpreter: ``gymnasium.make`` works after importing only the package, which stays light."""
    code = (
        "import sys, emgps_casadi, gymnasium\n"
        "env = gymnasium.make('emgps/PointMass-v0')\n"
        "assert isinstance(env.unwrapped, emgps_casadi.PointMass)\n"
        "heavy = [m for m in ('torch', 'casadi', 'sklearn') if m in sys.modules]\n"
        "assert not heavy, heavy\n"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr


def test_top_level_exports():
    from emgps_casadi.config import load_task
    from emgps_casadi.envs import PointMass

    assert emgps_casadi.PointMass is PointMass and emgps_casadi.load_task is load_task
    assert set(emgps_casadi.__all__) <= set(dir(emgps_casadi))


SPLIT_NAMES = {
    "SymbolicInference": "graphs", "symbolic_inference": "graphs", "symbolic_lgssm_loglik": "lgssm_graph",
    "pack_model": "packing", "pack_moments": "packing", "pack_lgssm": "packing", "pack_sequences": "packing",
}
"""The names of the symbolic side and the one-idea module each is defined in."""


def _log_normal(y, mean, var):
    return -0.5 * (math.log(2 * math.pi * var) + (y - mean) ** 2 / var)


@pytest.mark.parametrize("module", ["emgps_casadi.inference", "emgps_casadi.inference.symbolic"])
def test_inference_names_survive_the_split(module):
    """Each name is the object its defining module holds, and does its job on a scalar problem (by hand)."""
    import importlib

    from emgps_casadi.controllers import LinearGaussianController
    from emgps_casadi.inference import LGSSM, Moments, TVLGModel

    mod = importlib.import_module(module)
    for name, home in SPLIT_NAMES.items():
        assert getattr(mod, name) is getattr(importlib.import_module(f"emgps_casadi.inference.{home}"), name), name

    # pack_sequences: column k·N + n holds step k of sequence n.
    y = np.arange(12.0).reshape(2, 3, 2)  # N = 2, K = 3, n = 2
    expect = np.empty((2, 6))
    for k in range(3):
        for n in range(2):
            expect[:, k * 2 + n] = y[n, k]
    np.testing.assert_array_equal(mod.pack_sequences(y), expect)
    np.testing.assert_array_equal(mod.pack_sequences(y[1]), y[1].T)

    # pack_lgssm (no inputs): one column [A, b, C, d, Q, R, S] per step.
    lg = LGSSM(A=[[[0.9]], [[0.8]]], b=[[0.1], [0.2]], C=[[[2.0]], [[3.0]]], d=[[0.3], [0.4]],
               Q=[[[0.5]], [[0.6]]], R=[[[0.7]], [[0.9]]], S=[[[0.05]], [[-0.1]]])
    np.testing.assert_array_equal(mod.pack_lgssm(lg), [[0.9, 0.8], [0.1, 0.2], [2.0, 3.0], [0.3, 0.4],
                                                       [0.5, 0.6], [0.7, 0.9], [0.05, -0.1]])

    # pack_moments: vec Φ, vec Ψ, vec S column-major, then N.
    Phi, Psi, S = np.array([[[1.0, 2.0], [2.0, 5.0]]]), np.array([[[3.0, 4.0], [6.0, 7.0]]]), np.array([[[8.0, 9.0], [9.0, 11.0]]])
    np.testing.assert_array_equal(mod.pack_moments(Moments(Phi, Psi, S, 4)).ravel(),
                                  [1, 2, 2, 5, 3, 6, 4, 7, 8, 9, 9, 11, 4])

    # pack_model (nx = nu = ny = 1): Ad, Bd, Ay, By, cd, cy, vec Σ^P, ϖ.
    SP = np.array([[[0.2, 0.03], [0.03, 0.1]]])
    model = TVLGModel(Ad=[[[1.1]]], Bd=[[[0.5]]], Ay=[[[-0.4]]], By=[[[0.25]]], cd=[[0.1]], cy=[[-0.2]], Sigma_P=SP,
                      x1_mean=[0.3], x1_cov=[[0.4]], measurement_variance=0.05)
    np.testing.assert_array_equal(mod.pack_model(model).ravel(), [1.1, 0.5, -0.4, 0.25, 0.1, -0.2, 0.2, 0.03, 0.03, 0.1, 0.05])

    # symbolic_lgssm_loglik, K = 1: y_1 ~ N(C m1 + d, C² P1 + R).
    f = mod.symbolic_lgssm_loglik(1, 1, 1)
    one = LGSSM(A=[[[0.9]]], b=[[0.1]], C=[[[2.0]]], d=[[0.3]], Q=[[[0.5]]], R=[[[0.7]]], S=[[[0.05]]])
    m1, P1, y1 = 0.4, 0.6, 1.7
    val = float(f(mod.pack_lgssm(one), mod.pack_sequences([[y1]]), np.zeros((0, 1)), np.array([m1]), np.array([[P1]])))
    assert val == pytest.approx(_log_normal(y1, 2.0 * m1 + 0.3, 4.0 * P1 + 0.7), abs=1e-12)

    # symbolic_inference / SymbolicInference, K = 1: u = F x̃ + e + N(0, σ²), x̃ = x + N(0, ϖ), so
    # y_1 = (Ay + By F) x_1 + By e + cy + noise of variance (Ay + By F)² P1 + By² (σ² + F² ϖ) + Σ^P_yy.
    F, e, var = -0.8, 0.6, 0.3
    ctrl = LinearGaussianController.from_covariance([[[F]]], [[e]], [[[var]]])
    si = mod.symbolic_inference(1, 1, 1, 1)
    assert isinstance(si, mod.SymbolicInference) and si is mod.symbolic_inference(1, 1, 1, 1)
    a = -0.4 + 0.25 * F
    mean = a * 0.3 + 0.25 * e - 0.2
    variance = a * a * 0.4 + 0.25 ** 2 * (var + F * F * 0.05) + 0.1
    for graphs in (si, mod.SymbolicInference(1, 1, 1, 1)):
        assert float(graphs.loglik(*graphs.inputs(ctrl, model, [[y1]]))) == pytest.approx(
            _log_normal(y1, mean, variance), abs=1e-12)
