"""Study: this project's GPS numerics side by side with GPS's own, on the same problems (SPEC §8).

GPS's per-step η search (``traj_opt_lqr_python.py`` with ``cons_per_step``) is rewritten in NumPy
in ``tests/gps_reference.py``; this script runs it and :func:`~emgps_casadi.trajopt.kl_lqr.kl_lqr_per_step`
on the same problems and measures what each departure changes:

- **concave steps**: random 10-step systems whose cost rewards large actions at one step (seeds ×
  concavities × bounds): how often each search meets every per-step bound within 10 %;
- **a stale bracket**: the point mass from GPS's ``init_pd`` (zero mean, variance 5) with per-step
  bounds summing to 2: the largest ``KL_k/ε_k`` each search leaves;
- **the same route**: convex random systems where no bracket goes stale: the largest relative
  difference of ``η`` (GPS's search given this project's frozen-step rule);
- **the policy linearisation**: an exactly linear time-varying policy on point-mass-like states
  (``y`` from 5 to 40) recovered by GPS's constant policy prior (this project's, now) and by the
  uncentred ridge this project used before; the gains invented at a deterministic ``x₀``.

Writes ``OUT/results.json`` and ``OUT/gps_fidelity.md``, stamped with the git revision and date,
and with ``--doc`` copies the markdown there (``docs/gps_fidelity.md``).

Usage::

    python examples/gps_fidelity.py [--out results/gps_fidelity] [--doc docs/gps_fidelity.md]
"""

from __future__ import annotations

import argparse
import datetime
import sys
from pathlib import Path

import numpy as np

from emgps_casadi.config import Task
from emgps_casadi.controllers import LinearGaussianController
from emgps_casadi.costs import QuadraticCost
from emgps_casadi.envs import exact_linear_dynamics
from emgps_casadi.files import git_revision, write_json
from emgps_casadi.gps import linearize_policy
from emgps_casadi.trajopt.kl_lqr import kl_lqr_per_step, quadratic_cost_terms

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))
from gps_reference import gps_per_step_search  # noqa: E402  (the rewrite of GPS's search)

TOL = 0.1  # GPS's: |KL_k − ε_k| < 0.1 ε_k


def random_system(seed: int, K: int = 10, nx: int = 3, nu: int = 2):
    rng = np.random.default_rng(seed)
    A = np.eye(nx) + 0.2 * rng.standard_normal((K, nx, nx))
    B = rng.standard_normal((K, nx, nu))
    c = rng.standard_normal((K, nx))
    W = np.stack([0.1 * np.eye(nx)] * K)
    cost = QuadraticCost(np.diag(rng.uniform(0.5, 2.0, nx)), 0.3 * np.eye(nu), rng.standard_normal(nx), np.zeros(nu))
    C, cv = quadratic_cost_terms(cost)
    return A, B, c, W, np.repeat(C[None], K, 0), np.repeat(cv[None], K, 0)


def both_searches(A, B, c, W, C, cv, m1, P1, prev, eps, freeze=False) -> dict:
    ours = kl_lqr_per_step(A, B, c, W, (C, cv), m1, P1, prev, eps, tol=TOL)
    gps = gps_per_step_search(A, B, c, W, C, cv, m1, P1, prev, eps, tol=TOL, freeze_converged=freeze)
    return {"ours_converged": bool(ours.status == "converged" and np.all(np.abs(ours.kl / eps - 1) < TOL)),
            "ours_rounds": int(ours.iterations), "ours_worst_ratio": float(np.max(np.abs(np.log(np.maximum(ours.kl, 1e-300) / eps)))),
            "ours_kl_ratio": (ours.kl / eps).tolist(), "ours_eta": np.asarray(ours.eta).tolist(),
            "gps_converged": bool(gps.converged), "gps_rounds": int(gps.rounds), "gps_kl_ratio": (gps.kl / eps).tolist(),
            "gps_eta": gps.eta.tolist()}


def concave_steps() -> dict:
    cases = []
    for seed in range(6):
        for concavity in (0.0, 2.0, 10.0, 50.0):
            for bound in (0.1, 1.0):
                A, B, c, W, C, cv = random_system(seed)
                C[4, 3:, 3:] -= concavity * np.eye(2)
                prev = LinearGaussianController.constant(10, 3, 2, variance=1.0)
                r = both_searches(A, B, c, W, C, cv, np.zeros(3), 0.5 * np.eye(3), prev, np.full(10, bound))
                cases.append({"seed": seed, "concavity": concavity, "bound": bound, **r})
    return {"cases": cases, "n": len(cases), "ours_converged": sum(c["ours_converged"] for c in cases),
            "gps_converged": sum(c["gps_converged"] for c in cases),
            "ours_mean_rounds": float(np.mean([c["ours_rounds"] for c in cases]))}


def stale_bracket() -> dict:
    task = Task()
    A, B, c = exact_linear_dynamics(task)
    K = task.horizon
    A, B, c = np.broadcast_to(A, (K, 4, 4)), np.broadcast_to(B, (K, 4, 2)), np.broadcast_to(c, (K, 4))
    C, cv = quadratic_cost_terms(task.make_cost())
    m1, P1 = task.initial_moments(0)
    prev = LinearGaussianController.constant(K, 4, 2, variance=5.0)
    r = both_searches(A, B, c, np.broadcast_to(1e-6 * np.eye(4), (K, 4, 4)), np.repeat(C[None], K, 0),
                      np.repeat(cv[None], K, 0), m1, P1, prev, np.full(K, 2.0 / K))
    return {**r, "ours_max_ratio": max(r["ours_kl_ratio"]), "gps_max_ratio": max(r["gps_kl_ratio"])}


def same_route() -> dict:
    rows = []
    for seed in range(8):
        A, B, c, W, C, cv = random_system(seed)
        prev = LinearGaussianController.constant(10, 3, 2, variance=1.0)
        r = both_searches(A, B, c, W, C, cv, np.zeros(3), 0.5 * np.eye(3), prev, np.linspace(0.05, 0.4, 10), freeze=True)
        diff = float(np.max(np.abs(np.array(r["ours_eta"]) / np.array(r["gps_eta"]) - 1)))
        # the same route: both converged in the same number of rounds (no bracket was reopened)
        rows.append({"seed": seed, "both_converged": r["ours_converged"] and r["gps_converged"],
                     "same_route": r["ours_converged"] and r["gps_converged"] and r["ours_rounds"] == r["gps_rounds"],
                     "ours_rounds": r["ours_rounds"], "gps_rounds": r["gps_rounds"], "eta_rel_diff": diff})
    return {"rows": rows}


def uncentred_ridge(mean_fn, X, ridge=1e-6):
    """The linearisation this project used before (a ridge on ``[x, 1]`` scaled by mean(Z²)), for comparison."""
    N, K, nx = X.shape
    mu = mean_fn(X.reshape(N * K, nx)).reshape(N, K, -1)
    F, e = np.empty((K, mu.shape[2], nx)), np.empty((K, mu.shape[2]))
    for k in range(K):
        Z = np.hstack([X[:, k], np.ones((N, 1))])
        G = np.linalg.solve(Z.T @ Z + ridge * max(np.mean(Z**2), 1e-12) * N * np.eye(nx + 1), Z.T @ mu[:, k]).T
        F[k], e[k] = G[:, :nx], G[:, nx]
    return F, e


def linearisation() -> dict:
    rng = np.random.default_rng(0)
    K, N = 30, 20
    F = rng.standard_normal((K, 2, 4))
    e = 10 * rng.standard_normal((K, 2))
    X = np.empty((N, K, 4))
    X[:, :, 0] = rng.uniform(0, 5, (N, K))
    X[:, :, 1] = np.linspace(5, 40, K) + rng.standard_normal((N, K))  # the point mass's y: 5 → 40
    X[:, :, 2:] = rng.standard_normal((N, K, 2))
    X[:, 0] = X[0, 0]  # a deterministic first state
    rows = np.tile(np.arange(K), N)
    mean_fn = lambda x: np.einsum("rux,rx->ru", F[rows], x) + e[rows]  # noqa: E731
    lin = linearize_policy(mean_fn, X, 0.1 * np.eye(2))
    F_old, e_old = uncentred_ridge(mean_fn, X)
    return {"gps_prior": {"F_error": float(np.abs(lin.F[1:] - F[1:]).max()), "e_error": float(np.abs(lin.e[1:] - e[1:]).max()),
                          "F0_at_deterministic_x0": float(np.abs(lin.F[0]).max())},
            "uncentred_ridge": {"F_error": float(np.abs(F_old[1:] - F[1:]).max()), "e_error": float(np.abs(e_old[1:] - e[1:]).max()),
                                "F0_at_deterministic_x0": float(np.abs(F_old[0]).max())}}


def markdown(res: dict) -> str:
    cs, st, lin = res["concave_steps"], res["stale_bracket"], res["linearisation"]
    rows = res["same_route"]["rows"]
    route = [r for r in rows if r["same_route"]]
    parted = [r["seed"] for r in rows if not r["same_route"]]
    lines = [f"Generated by `examples/gps_fidelity.py` at revision `{res['revision']}` on {res['date']}.", "",
             "| problem | this project | GPS's search |", "|---|---|---|",
             f"| one concave step, {cs['n']} random systems: every bound met within 10 % | {cs['ours_converged']} "
             f"(mean {cs['ours_mean_rounds']:.0f} rounds) | {cs['gps_converged']} |",
             f"| point mass from `init_pd`, bounds summing to 2: largest KL_k/ε_k | {st['ours_max_ratio']:.2f} "
             f"| {st['gps_max_ratio']:.2f} |",
             f"| convex systems, same route ({len(route)} of {len(rows)}): largest relative η difference "
             f"| {max((r['eta_rel_diff'] for r in route), default=float('nan')):.1e} | (reference) |", "",
             "| policy linearisation, exact linear policy, y from 5 to 40 | max F error | max e error "
             "| max F₀ at a deterministic x₀ |", "|---|---|---|---|"]
    for name, label in (("gps_prior", "GPS's constant policy prior (now)"), ("uncentred_ridge", "uncentred ridge (before)")):
        r = lin[name]
        lines.append(f"| {label} | {r['F_error']:.1e} | {r['e_error']:.1e} | {r['F0_at_deterministic_x0']:.1e} |")
    lines += ["", f"On the other convex systems (seeds {parted}) a bracket went stale: this project's search reopened "
              "it and the routes part (GPS's converged there in "
              f"{sum(r['gps_rounds'] < 220 for r in rows if not r['same_route'])} of {len(parted)}).",
              "", "The same route is GPS's bracketing given this project's frozen-step rule (a step within its "
              "tolerance stays where it is); the concave and point-mass rows run GPS's search as it is."]
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", default=str(ROOT / "results" / "gps_fidelity"))
    parser.add_argument("--doc", default=None, help="also write the markdown here (docs/gps_fidelity.md)")
    args = parser.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    res = {"revision": git_revision(), "date": datetime.date.today().isoformat(), "concave_steps": concave_steps(),
           "stale_bracket": stale_bracket(), "same_route": same_route(), "linearisation": linearisation()}
    write_json(out / "results.json", res)
    text = markdown(res)
    (out / "gps_fidelity.md").write_text(text)
    if args.doc:
        Path(args.doc).parent.mkdir(parents=True, exist_ok=True)  # a missing folder is not a traceback after the run
        Path(args.doc).write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
