"""Shared numerics and atomic file writing against direct formulas."""

import json

import casadi as ca
import numpy as np
import pytest

from emgps_casadi.files import atomic_path, save_npz, write_json
from emgps_casadi.numerics import LOG_2PI, sample_gaussian, symmetrise


def test_log_2pi():
    assert LOG_2PI == pytest.approx(1.8378770664093453, abs=1e-15)


def test_symmetrise_numpy_stacks_and_casadi():
    M = np.random.default_rng(0).standard_normal((3, 4, 4))
    S = symmetrise(M)
    for k in range(3):
        np.testing.assert_allclose(S[k], (M[k] + M[k].T) / 2, atol=0)
    x = ca.SX.sym("x", 2, 2)
    f = ca.Function("f", [x], [symmetrise(x)])
    np.testing.assert_array_equal(np.array(f(M[0, :2, :2])), (M[0, :2, :2] + M[0, :2, :2].T) / 2)


def test_sample_gaussian_with_a_singular_covariance():
    rng = np.random.default_rng(1)
    mean, cov = np.array([1.0, -2.0, 3.0]), np.diag([0.4, 0.1, 0.0])
    x = sample_gaussian(mean, cov, rng, size=40000)
    assert x.shape == (40000, 3)
    np.testing.assert_array_equal(x[:, 2], 3.0)  # a zero-variance direction is never perturbed
    np.testing.assert_allclose(x.mean(0), mean, atol=0.01)
    np.testing.assert_allclose(np.cov(x.T), cov, atol=0.01)
    assert sample_gaussian(mean, cov, rng).shape == (3,)


def test_atomic_writes_leave_the_old_file_on_failure(tmp_path):
    path = tmp_path / "history.json"
    write_json(path, {"a": 1})
    assert json.loads(path.read_text()) == {"a": 1}
    with pytest.raises(RuntimeError), atomic_path(path) as tmp:
        tmp.write_text('{"a": 2, "trunc')
        raise RuntimeError("crash half-way")
    assert json.loads(path.read_text()) == {"a": 1}
    assert [p.name for p in tmp_path.iterdir()] == ["history.json"]  # no temporary file left


def test_save_npz_keeps_the_given_name(tmp_path):
    path = tmp_path / "rollouts.data"  # np.savez on a path would append ".npz"
    save_npz(path, x=np.arange(3.0))
    with np.load(path) as data:
        np.testing.assert_array_equal(data["x"], [0.0, 1.0, 2.0])
    assert [p.name for p in tmp_path.iterdir()] == ["rollouts.data"]
