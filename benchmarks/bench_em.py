"""Benchmark of one EM iteration at K = 30 on the point mass (SPEC §5–7).

Prints, measured side by side in one run: the time of one E-step (closed loop, Kalman
smoother, moments), one IPOPT M-step with the exact Hessian, one information-matrix
covariance update, and the ratio against a SciPy M-step on the same auxiliary function with
finite-difference gradients and nonlinear conjugate gradients (as the authors' scripts did),
both solved to the same tolerance.

Usage::

    python benchmarks/bench_em.py [--repeat 5] [--tol 1e-6] [--mode quadratic]
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
import scipy
import scipy.optimize

from emgps_casadi.config import Task
from emgps_casadi.controllers import LinearGaussianController
from emgps_casadi.em import EMSettings, EMTrajectoryOptimizer, mstep_solver
from emgps_casadi.envs import exact_linear_dynamics
from emgps_casadi.inference import TVLGModel, closed_loop, expected_loglik, expected_moments, kalman_smoother


def exact_point_mass_model(task: Task, K: int) -> TVLGModel:
    """The exact linear point mass (SPEC §1) with small process noise, a controller seeing x̃ (ϖ = 0.3)."""
    A, B, c = exact_linear_dynamics(task)
    Sigma_P = np.diag([1e-3, 1e-3, 1e-2, 1e-2, 1.0])
    rep = lambda M: np.broadcast_to(M, (K,) + np.shape(M)).copy()  # noqa: E731
    return TVLGModel(
        Ad=rep(A), Bd=rep(B), Ay=np.zeros((K, 1, 4)), By=np.zeros((K, 1, 2)), cd=rep(c), cy=np.zeros((K, 1)),
        Sigma_P=rep(Sigma_P), x1_mean=np.array(task.conditions[0].mean), x1_cov=np.diag([0.1, 0.1, 1e-4, 1e-4]),
        measurement_noise=task.noise.variance,
    )


def timed(fn, repeat):
    times, out = [], None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--tol", type=float, default=1e-6, help="tolerance of both M-step solvers")
    ap.add_argument("--mode", default="quadratic")
    ap.add_argument("--scipy-budget", type=float, default=300.0, help="seconds SciPy may take at most")
    args = ap.parse_args(argv)

    task = Task()
    K, nx, nu = task.horizon, 4, 2
    model = exact_point_mass_model(task, K)
    cost = task.make_cost()
    e0 = np.tile([1.5, 5.5], (K, 1))
    ctl = LinearGaussianController.constant(K, nx, nu, variance=0.5).with_params(e=e0)
    opt = EMTrajectoryOptimizer(cost, EMSettings.paper(mode=args.mode, ipopt_tol=args.tol))
    prob = opt.problem(model)  # the observation problem of the default settings
    pm, Y = prob.model, prob.y
    m1, P1 = model.x1_mean, model.x1_cov
    print(f"point mass, K={K}, nx={nx}, nu={nu}, ny={pm.ny} ({args.mode} mode), θ has {ctl.to_theta().size} entries")

    t0 = time.perf_counter()
    solver = mstep_solver(K, nx, nu, pm.ny, tol=args.tol)
    print(f"M-step NLP build (once per shape):        {time.perf_counter() - t0:8.3f} s")

    def estep():
        sm = kalman_smoother(closed_loop(pm, ctl), Y, m1, P1)
        return expected_moments(sm, Y)

    t_e, mom = timed(estep, args.repeat)
    params = solver.params(pm, mom)
    theta0 = ctl.to_theta()
    t_m, (theta_ip, st) = timed(lambda: solver.solve(theta0, params, chol_floor=0.01), args.repeat)
    print(f"E-step (closed loop, smoother, moments):  {t_e * 1e3:8.2f} ms")
    print(f"M-step, IPOPT exact Hessian:              {t_m * 1e3:8.2f} ms  ({st['iterations']} iterations, {st['status']})")

    opt.iterate(prob, ctl, m1, P1)  # builds the likelihood-Hessian graph once
    t_c = []
    for _ in range(args.repeat):
        _, rec = opt.iterate(prob, ctl, m1, P1)
        t_c.append(rec.seconds["covariance"])
    t_cov = statistics.median(t_c)
    print(f"covariance update (information matrix):   {t_cov * 1e3:8.2f} ms  (accepted: {rec.accepted})")

    def neg_aux(th):
        try:
            c = LinearGaussianController.from_theta(th, K, nx, nu)
        except ValueError:  # a non-positive Cholesky diagonal: outside the parameterisation
            return 1e30
        return -expected_loglik(pm, c, mom)

    # Same tolerance: SciPy stops once its objective is within tol·|𝓛*| of IPOPT's optimum
    # (or at its own gtol, or at --scipy-budget seconds), so both answers are equally good.
    aux_ip = expected_loglik(pm, LinearGaussianController.from_theta(theta_ip, K, nx, nu), mom)
    target = aux_ip - args.tol * abs(aux_ip)

    class Reached(Exception):
        pass

    t0 = time.perf_counter()
    state = {"nit": 0, "best": -np.inf}

    def callback(xk):
        state["nit"] += 1
        state["best"] = max(state["best"], -neg_aux(xk))
        if state["best"] >= target or time.perf_counter() - t0 > args.scipy_budget:
            raise Reached

    try:
        scipy.optimize.minimize(neg_aux, theta0, method="CG", callback=callback,
                                options={"gtol": args.tol, "maxiter": 100000})
    except Reached:
        pass
    t_sp = time.perf_counter() - t0
    reached = state["best"] >= target
    print(f"M-step, SciPy CG, finite differences:     {t_sp * 1e3:8.1f} ms  ({state['nit']} iterations, "
          f"{'reached' if reached else 'did NOT reach'} IPOPT's objective within tol)")
    print(f"  auxiliary: IPOPT {aux_ip:.6f}, SciPy {state['best']:.6f} (gap {aux_ip - state['best']:.2e})")
    print(f"ratio SciPy / IPOPT M-step time:          {t_sp / t_m:8.1f} x" + ("" if reached else " (a lower bound)"))
    print(f"(numpy {np.__version__}, scipy {scipy.__version__})")


if __name__ == "__main__":
    main()
