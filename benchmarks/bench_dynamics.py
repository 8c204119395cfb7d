"""Benchmark of the dynamics fit on the point mass (SPEC §2, sysid-prototype-findings).

Prints, measured side by side in one run:

1. the one-step prediction error on the *true* states (RMSE of ``x_{k+1}`` predicted from the
   true ``x_k, u_k`` by the fitted per-step model, on fresh rollouts) for the naive, BCLS and
   noise-aware (``latent-ipopt``) fits at ``ϖ`` = 0.3, 0.1, 0.03, with the ratio naive/noise-aware;
2. the fit time for ``M = 20``, ``K = 30`` for every identification method, and of the whole
   :func:`fit_dynamics` with and without the GMM prior;
3. EM against IPOPT on the same data: iterations, seconds, log-likelihood reached.

The data come from a proportional controller on the noisy position, ``u = -g (p̃ - p*) + η``,
``η ~ N(0, s I)``. Usage::

    python benchmarks/bench_dynamics.py [--M 50] [--seeds 3] [--gain 4] [--exploration 0.5] [--quick]
"""

from __future__ import annotations

import argparse
import platform
import time

import casadi as ca
import numpy as np

from emgps_casadi.dynamics import DynamicsSettings, GMMPrior, em_fit, fit_dynamics, identify, ipopt_fit, naive_fit
from emgps_casadi.envs import PointMass, exact_linear_dynamics, proportional_controller
from emgps_casadi.rollouts import sample_rollouts


def rollouts(noise: float, M: int, exploration: float, gain: float, seed: int):
    env = PointMass(noise=noise)
    ctl = proportional_controller(env.task, gain=gain, variance=exploration)
    return env, sample_rollouts(env, ctl, [0], M, seed=seed)


def one_step_rmse(model, test) -> tuple[float, float]:
    """Return the RMSE of the predicted next position and velocity on true states."""
    x, u = test.states, test.actions
    pred = np.einsum("kij,nkj->nki", model.Ad, x[:, :-1]) + np.einsum("kij,nkj->nki", model.Bd, u) + model.cd
    err = pred - x[:, 1:]
    return float(np.sqrt(np.mean(err[..., :2] ** 2))), float(np.sqrt(np.mean(err[..., 2:] ** 2)))


def section_prediction(args) -> None:
    print(f"\n1. One-step prediction error on true states (M = {args.M}, s = {args.exploration}, "
          f"gain {args.gain}, {args.seeds} datasets, 50 test rollouts each); position | velocity RMSE")
    methods = ("naive", "bcls", "latent-ipopt")
    print(f"{'ϖ':>6} " + " ".join(f"{m:>21}" for m in methods) + f" {'naive/aware (pos)':>18} {'A00 aware':>10}")
    for noise in (0.3, 0.1, 0.03):
        res = {m: [] for m in methods}
        a00 = []
        for seed in range(args.seeds):
            env, tr = rollouts(noise, args.M, args.exploration, args.gain, seed)
            _, test = rollouts(noise, 50, args.exploration, args.gain, 1000 + seed)
            for m in methods:
                model = fit_dynamics(tr, None, DynamicsSettings.for_task(env.task, method=m))
                res[m].append(one_step_rmse(model, test))
                if m == "latent-ipopt":
                    a00.append(model.Ad[:, 0, 0].mean())
        mean = {m: np.mean(res[m], axis=0) for m in methods}
        cells = " ".join(f"{mean[m][0]:10.4f} | {mean[m][1]:8.4f}" for m in methods)
        print(f"{noise:6.2f} {cells} {mean['naive'][0] / mean['latent-ipopt'][0]:18.1f} {np.mean(a00):10.3f}")


def section_timing(args) -> None:
    print("\n2. Fit time, M = 20, K = 30 (ϖ = 0.3, s = 2); median over repeats on fresh data")
    env, tr = rollouts(0.3, 20, 2.0, args.gain, 499)
    t0 = time.perf_counter()
    identify(tr.observations, tr.actions, DynamicsSettings.for_task(env.task))
    print(f"  {'first latent-ipopt call (builds the graph, once per shape)':60s} {time.perf_counter() - t0:8.3f} s")
    times: dict[str, list] = {}
    iters: dict[str, list] = {}
    for rep in range(args.repeats):
        env, tr = rollouts(0.3, 20, 2.0, args.gain, 500 + rep)
        for m in ("naive", "bcls", "latent-ipopt", "latent-em"):
            if m == "latent-em" and rep >= args.em_repeats:
                continue
            s = DynamicsSettings.for_task(env.task, method=m)
            t0 = time.perf_counter()
            ident = identify(tr.observations, tr.actions, s)
            times.setdefault(f"identify {m}", []).append(time.perf_counter() - t0)
            iters.setdefault(f"identify {m}", []).append(ident.n_iter)
        s = DynamicsSettings.for_task(env.task)
        for label, prior in (("fit_dynamics (latent-ipopt), no GMM", None),
                             ("fit_dynamics (latent-ipopt) + GMM prior", GMMPrior.from_settings(s))):
            t0 = time.perf_counter()
            fit_dynamics(tr, prior, s)
            times.setdefault(label, []).append(time.perf_counter() - t0)
    base = np.median(times["identify latent-ipopt"])
    for label, ts in times.items():
        it = f"  ({np.median(iters[label]):.0f} iterations)" if label in iters and np.median(iters[label]) else ""
        print(f"  {label:60s} {np.median(ts):8.3f} s   x{np.median(ts) / base:6.2f} of latent-ipopt{it}")


def section_em_vs_ipopt(args) -> None:
    print("\n3. EM vs IPOPT on the same latent-state likelihood (ϖ = 0.3, K = 30, naive start)")
    print(f"  {'data':18s} {'EM its':>7} {'EM s':>7} {'EM loglik':>11} {'IPOPT its':>9} {'IPOPT s':>8} "
          f"{'IPOPT loglik':>12} {'time ratio':>10} {'A00 EM/IPOPT':>14}")
    for M, s in ((20, 2.0), (50, 0.5))[: 1 if args.quick else 2]:
        env, tr = rollouts(0.3, M, s, args.gain, 700)
        R = 0.3 * np.eye(4)
        init = naive_fit(tr.observations, tr.actions, R)
        ipopt_fit(tr.observations, tr.actions, R, init)  # build the graph first: time the solve alone
        ip = ipopt_fit(tr.observations, tr.actions, R, init)
        em = em_fit(tr.observations, tr.actions, R, init, max_iterations=args.em_max_iterations)
        print(f"  M={M:<3d} s={s:<11} {em.n_iter:7d} {em.wall_time:7.1f} {em.loglik:11.2f} {ip.n_iter:9d} "
              f"{ip.wall_time:8.2f} {ip.loglik:12.2f} {em.wall_time / ip.wall_time:10.1f} "
              f"{em.A[0, 0]:6.3f}/{ip.A[0, 0]:.3f}")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--M", type=int, default=50, help="rollouts per fit in section 1")
    p.add_argument("--seeds", type=int, default=3, help="datasets per noise level in section 1")
    p.add_argument("--gain", type=float, default=4.0, help="proportional gain g of the data controller")
    p.add_argument("--exploration", type=float, default=0.5, help="exploration variance s in section 1")
    p.add_argument("--repeats", type=int, default=3, help="timing repeats in section 2")
    p.add_argument("--em-repeats", type=int, default=1, help="of which with EM (slow)")
    p.add_argument("--em-max-iterations", type=int, default=3000)
    p.add_argument("--quick", action="store_true", help="one dataset, fewer repeats")
    args = p.parse_args()
    if args.quick:
        args.seeds, args.repeats = 1, 1
    A0, B0, c0 = exact_linear_dynamics()
    print(f"python {platform.python_version()}, casadi {ca.__version__}, numpy {np.__version__}, "
          f"{platform.processor() or platform.machine()}")
    print(f"exact physics (SPEC §1): A00 = {A0[0, 0]:.3f}, B00 = {B0[0, 0]:.4f}, B20 = {B0[2, 0]:.4f}")
    section_prediction(args)
    section_timing(args)
    section_em_vs_ipopt(args)


if __name__ == "__main__":
    main()
