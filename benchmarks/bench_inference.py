"""Benchmark of the inference core on one point-mass-sized problem (SPEC §4, ecosystem notes §2).

Prints, side by side and measured in one run: the graph build times of the symbolic
Functions (in memory; built and saved to an on-disk cache; loaded from it), the evaluation times of ``L_θ(Y)``, of
its gradient and of the covariance-block Hessian for the MX and SX constructions, and the
NumPy and pykalman smoother times, with ratios.

Usage::

    python benchmarks/bench_inference.py [--K 30] [--N 1] [--repeat 7] [--full-hessian]

pykalman has no process/measurement cross-covariance, so it runs on the same matrices with
``S`` dropped: its numbers are timings only.
"""

from __future__ import annotations

import argparse
import platform
import statistics
import tempfile
import time

import casadi as ca
import numpy as np

from emgps_casadi.config import Task
from emgps_casadi.controllers import LinearGaussianController
from emgps_casadi.envs import exact_linear_dynamics
from emgps_casadi.inference import TVLGModel, closed_loop, kalman_smoother
from emgps_casadi.inference.symbolic import SymbolicInference

FUNCTIONS = ("loglik", "loglik_grad", "loglik_hess_cov", "smoother", "expected_hess")


def point_mass_model(K: int, rng: np.random.Generator, dt: float = 0.05, damping: float = 0.1) -> TVLGModel:
    """Return a velocity-actuated point mass (SPEC §1) with a linear cost channel and small noise."""
    Ad, Bd, cd = exact_linear_dynamics(Task().replace(physics__dt=dt, physics__damping=damping))
    Ay = np.array([[-0.1, -0.1, 0.0, 0.0]])
    By = np.zeros((1, 2))
    Sigma_P = np.diag([1e-3, 1e-3, 1e-2, 1e-2, 1e-1])
    rep = lambda M: np.broadcast_to(M, (K,) + M.shape).copy()  # noqa: E731
    jitter = 1e-3 * rng.standard_normal((K, 4, 4))  # time variation, as a fitted model has
    return TVLGModel(
        Ad=rep(Ad) + jitter, Bd=rep(Bd), Ay=rep(Ay), By=rep(By), cd=rep(cd), cy=np.ones((K, 1)),
        Sigma_P=rep(Sigma_P), x1_mean=np.array([0.0, 5.0, 0.0, 0.0]), x1_cov=np.diag([0.1, 0.1, 1e-6, 1e-6]),
    )


def time_call(fn, args, repeat: int, min_time: float = 0.05) -> float:
    """Return the median seconds per call of ``fn(*args)`` over ``repeat`` batches."""
    fn(*args)
    n, t = 1, 0.0
    while True:
        t0 = time.perf_counter()
        for _ in range(n):
            fn(*args)
        t = time.perf_counter() - t0
        if t >= min_time or n >= 10_000:
            break
        n *= 4
    samples = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        for _ in range(n):
            fn(*args)
        samples.append((time.perf_counter() - t0) / n)
    return statistics.median(samples)


def fmt(seconds: float) -> str:
    if seconds < 1e-3:
        return f"{seconds * 1e6:8.1f} µs"
    if seconds < 1.0:
        return f"{seconds * 1e3:8.2f} ms"
    return f"{seconds:8.2f} s "


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--K", type=int, default=30, help="horizon (default 30)")
    parser.add_argument("--N", type=int, default=1, help="number of measurement sequences (default 1)")
    parser.add_argument("--repeat", type=int, default=7, help="timing batches per figure (default 7)")
    parser.add_argument("--full-hessian", action="store_true", help="also build and time the dense Hessian of L")
    args = parser.parse_args(argv)
    K, N, nx, nu, ny = args.K, args.N, 4, 2, 1

    rng = np.random.default_rng(0)
    model = point_mass_model(K, rng)
    ctrl = LinearGaussianController.constant(K, nx, nu, e=[0.0, 10.0], variance=0.5,
                                             F=np.hstack([-np.eye(2), np.zeros((2, 2))]))
    y = np.ones((N, K, ny)) if N > 1 else np.ones((K, ny))
    lg = closed_loop(model, ctrl)

    print(f"K={K}, nx={nx}, nu={nu}, ny={ny}, N={N}, θ has {K * (nu * nx + nu + nu * (nu + 1) // 2)} entries")
    print(f"casadi {ca.__version__}, numpy {np.__version__}, Python {platform.python_version()}, {platform.machine()}")

    funcs = list(FUNCTIONS) + (["loglik_hess"] if args.full_hessian else [])
    evals = {}
    print("\nGraph build (seconds; build = in memory, cold = build and save to disk, cached = load from disk):")
    cols = [f"{c} {w}" for c in ("mx", "sx") for w in ("build", "cold", "cached")]
    print(f"  {'function':18s} " + " ".join(f"{h:>10s}" for h in cols))
    builds = {}
    for construction in ("mx", "sx"):
        plain = SymbolicInference(K, nx, nu, ny, N=N, construction=construction)
        for name in funcs:
            getattr(plain, name)
        with tempfile.TemporaryDirectory() as cache:
            cold = SymbolicInference(K, nx, nu, ny, N=N, construction=construction, cache_dir=cache)
            for name in funcs:
                getattr(cold, name)
            warm = SymbolicInference(K, nx, nu, ny, N=N, construction=construction, cache_dir=cache)
            for name in funcs:
                getattr(warm, name)
        builds[construction] = (plain.build_times, cold.build_times, warm.build_times)
        evals[construction] = plain
    for name in funcs:
        row = [builds[c][i][name] for c in ("mx", "sx") for i in range(3)]
        print(f"  {name:18s} " + " ".join(f"{v:10.3f}" for v in row))
    tot = [sum(builds[c][i].values()) for c in ("mx", "sx") for i in range(3)]
    print(f"  {'total':18s} " + " ".join(f"{v:10.3f}" for v in tot))

    si = evals["mx"]
    inputs = si.inputs(ctrl, model, y)
    L_ref = float(np.sum(kalman_smoother(lg, y, model.x1_mean, model.x1_cov).loglik))
    for c, s in evals.items():
        assert abs(float(s.loglik(*inputs)) - L_ref) < 1e-8 * max(1.0, abs(L_ref)), c

    t = {}
    for c, s in evals.items():
        t[c, "L"] = time_call(s.loglik, inputs, args.repeat)
        t[c, "grad"] = time_call(s.loglik_grad, inputs, args.repeat)
        t[c, "hess_cov"] = time_call(s.loglik_hess_cov, inputs, max(3, args.repeat // 2), min_time=0.2)
        t[c, "smoother"] = time_call(s.smoother, inputs, args.repeat)
        if args.full_hessian:
            t[c, "hess"] = time_call(s.loglik_hess, inputs, 3, min_time=0.5)
    t["numpy", "smoother"] = time_call(lambda: kalman_smoother(lg, y, model.x1_mean, model.x1_cov), (), args.repeat)

    try:
        import pykalman

        Y = y if N > 1 else y[None]
        kf = pykalman.KalmanFilter(
            transition_matrices=lg.A[:-1], observation_matrices=lg.C, transition_covariance=lg.Q[:-1],
            observation_covariance=lg.R, transition_offsets=lg.b[:-1], observation_offsets=lg.d,
            initial_state_mean=model.x1_mean, initial_state_covariance=model.x1_cov,
        )
        t["pykalman", "smoother"] = time_call(lambda: [kf.smooth(Yn) for Yn in Y], (), args.repeat)
    except ImportError:
        t["pykalman", "smoother"] = float("nan")

    n_sigma = si.sigma_index.size
    print("\nEvaluation (median per call):")
    print(f"  {'quantity':34s} {'mx':>12s} {'sx':>12s} {'mx/sx':>7s}")
    rows = [("L_θ(Y)", "L"), ("L and ∇L", "grad"), (f"Hessian columns [{si.n_theta}×{n_sigma}]", "hess_cov"),
            ("symbolic smoother", "smoother")]
    if args.full_hessian:
        rows.append((f"full Hessian [{si.n_theta}×{si.n_theta}]", "hess"))
    for label, key in rows:
        a, b = t["mx", key], t["sx", key]
        print(f"  {label:34s} {fmt(a):>12s} {fmt(b):>12s} {a / b:7.2f}")
    print(f"  {'NumPy smoother (kalman_smoother)':34s} {fmt(t['numpy', 'smoother']):>12s}")
    print(f"  {'pykalman smoother (S dropped)':34s} {fmt(t['pykalman', 'smoother']):>12s}")

    print("\nRatios:")
    for c in ("mx", "sx"):
        print(f"  {c}: ∇L / L = {t[c, 'grad'] / t[c, 'L']:.1f}, "
              f"Hessian columns / ∇L = {t[c, 'hess_cov'] / t[c, 'grad']:.0f} (for {n_sigma} directions), "
              f"L / NumPy smoother = {t[c, 'L'] / t['numpy', 'smoother']:.2f}")
    print(f"  pykalman / NumPy smoother = {t['pykalman', 'smoother'] / t['numpy', 'smoother']:.2f}")


if __name__ == "__main__":
    main()
