"""Compiled casadi kernels against the interpreted Functions they replace, and the fallbacks.

:func:`~emgps_casadi.compiled_kernels.compiled` must return a Function with the same results as
casadi's virtual machine (the C keeps every operation and its order, so the tests ask for 1e-10
and see equality), reuse its cache, and fall back to the interpreted Function, saying why, when
compilation is off or fails.
"""

import casadi as ca
import numpy as np
import pytest

from emgps_casadi import compiled_kernels as ck
from emgps_casadi.errors import UsageError
from emgps_casadi.inference import closed_loop, kalman_filter
from emgps_casadi.inference.filter_hessian import FilterHessian
from random_problems import rand_controller, rand_model


def _function(name="probe"):
    x, y = ca.SX.sym("x", 3), ca.SX.sym("y", 2)
    f = ca.vertcat(ca.sin(x[0]) * y[0] + x[1] ** 3, ca.exp(-x[2] * y[1]) / (1 + x[0] ** 2))
    return ca.Function(name, [x, y], [f, ca.densify(ca.jacobian(f, x))])


@pytest.fixture
def cache(tmp_path, monkeypatch):
    monkeypatch.setenv("EMGPS_KERNEL_CACHE", str(tmp_path))
    monkeypatch.delenv("EMGPS_COMPILE", raising=False)
    return tmp_path


@pytest.mark.skipif(ck.compiler() is None, reason="no C compiler on this machine")
def test_a_compiled_function_equals_the_interpreted_one_and_is_cached(cache):
    fn = _function()
    fast = ck.compiled(fn)
    assert fast is not fn and ck.kernel_report()["kernels"]["probe(3, 2)"] == "compiled"
    rng = np.random.default_rng(0)
    for _ in range(5):
        x, y = rng.normal(size=3), rng.normal(size=2)
        for a, b in zip(fast(x, y), fn(x, y)):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-10, atol=1e-14)
    assert len(list(cache.glob("*.so"))) == 1
    ck.compiled(fn)
    assert ck.kernel_report()["kernels"]["probe(3, 2)"] == "loaded"
    # another graph under the same name gets another library, never the stale one
    x = ca.SX.sym("x", 3)
    other = ca.Function("probe", [x, ca.SX.sym("y", 2)], [ca.vertcat(x[0], x[1]), ca.densify(ca.jacobian(x, x))])
    ck.compiled(other)
    assert len(list(cache.glob("*.so"))) == 2


def test_compilation_off_or_failing_falls_back_to_the_interpreted_function(cache, monkeypatch, tmp_path):
    fn = _function("fallback")
    monkeypatch.setenv("EMGPS_COMPILE", "off")
    assert ck.compiled(fn) is fn
    assert ck.kernel_report()["kernels"]["fallback(3, 2)"] == "interpreted: EMGPS_COMPILE is off"
    monkeypatch.setenv("EMGPS_COMPILE", "auto")
    broken = tmp_path / "cc"
    broken.write_text("#!/bin/sh\necho 'no such compiler' >&2\nexit 3\n")
    broken.chmod(0o755)
    monkeypatch.setenv("CC", str(broken))
    assert ck.compiled(fn) is fn
    state = ck.kernel_report()["kernels"]["fallback(3, 2)"]
    assert state.startswith("interpreted: compilation failed") and "no such compiler" in state
    assert not list(cache.glob("*.so"))


def test_an_unknown_compile_mode_is_named(monkeypatch):
    monkeypatch.setenv("EMGPS_COMPILE", "fast")
    with pytest.raises(UsageError, match="EMGPS_COMPILE must be 'auto' or 'off'"):
        ck.compiled(_function())


@pytest.mark.skipif(ck.compiler() is None, reason="no C compiler on this machine")
@pytest.mark.parametrize("N", [1, 3])
def test_the_newton_hessian_compiled_equals_interpreted_and_its_likelihood_numpys(N):
    K, nx, nu, ny = 5, 3, 2, 1
    rng = np.random.default_rng(N)
    model, ctrl = rand_model(rng, K, nx, nu, ny), rand_controller(rng, K, nx, nu)
    model = model.replace(measurement_variance=rng.uniform(0.0, 0.3, nx))
    y = rng.standard_normal((N, K, ny))
    fast, slow = FilterHessian(K, nx, nu, ny, compile="now"), FilterHessian(K, nx, nu, ny, compile="never")
    assert all(getattr(fast, k).class_name() == "External" for k in ("_seq", "_cov", "_seq_hess", "_cov_hess"))
    for a, b in zip(fast(ctrl, model, y), slow(ctrl, model, y)):
        np.testing.assert_allclose(a, b, rtol=1e-10, atol=1e-12 * np.abs(b).max())
    ref = float(np.sum(kalman_filter(closed_loop(model, ctrl), y, model.x1_mean, model.x1_cov).loglik))
    assert fast.loglik(ctrl, model, y) == pytest.approx(ref, rel=1e-12)
    assert slow.loglik(ctrl, model, y) == pytest.approx(ref, rel=1e-12)


@pytest.mark.skipif(ck.compiler() is None, reason="no C compiler on this machine")
def test_a_deferred_newton_hessian_compiles_after_enough_calls_and_loads_what_is_cached(cache, monkeypatch):
    import importlib

    fh_module = importlib.import_module("emgps_casadi.inference.filter_hessian")  # the package exports a function of that name
    monkeypatch.setattr(fh_module, "COMPILE_AFTER", 3)
    K, nx, nu, ny = 4, 2, 1, 1
    rng = np.random.default_rng(5)
    model, ctrl = rand_model(rng, K, nx, nu, ny), rand_controller(rng, K, nx, nu)
    y = rng.standard_normal((2, K, ny))
    lazy = FilterHessian(K, nx, nu, ny)
    ref = FilterHessian(K, nx, nu, ny, compile="never")(ctrl, model, y)
    lazy(ctrl, model, y), lazy.loglik(ctrl, model, y)
    assert not list(cache.glob("*.so"))  # two calls: nothing compiled
    assert not lazy.kernels_compiled
    for a, b in zip(lazy(ctrl, model, y), ref):  # the third compiles, then evaluates compiled
        np.testing.assert_allclose(a, b, rtol=1e-10, atol=1e-12 * np.abs(b).max())
    assert len(list(cache.glob("*.so"))) == 6  # four Hessian kernels, two of the likelihood
    assert isinstance(lazy.loglik(ctrl, model, y), float) and lazy.kernels_compiled
    fresh = FilterHessian(K, nx, nu, ny)  # a new process's instance: loaded at once
    assert fresh._seq_hess.class_name() == "External" and fresh.kernels_compiled
    never = FilterHessian(K, nx, nu, ny, compile="never")
    assert never._seq_hess.class_name() != "External" and not never.kernels_compiled
