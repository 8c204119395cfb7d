"""Study: does EM reach the exact-model optimum (SPEC §7b)?

Two parts, both judged by the paper's success test and the expected / true cost-to-go beside
the exact-model optimum ("oracle") and the noise-blind LQR (SPEC §10):

1. **Exact model, no refit.** EM on the exact linear point mass from the noise-blind LQR and from
   the weak drift controller, with the default ``"newton"`` step rule in each of the Newton
   step's coordinates (``EMSettings.newton_coordinates``) and the paper's iteration: expected
   cost (closed form), simulated success and the late gains per iteration.
2. **True system, with refits.** The real loop (sample 10 rollouts per condition, refit the
   dynamics with the true states latent, one EM iteration, evaluate on 100 fresh rollouts) from
   both starts over several seeds, in each coordinates compared; per seed and condition the
   last iteration's cost, Monte-Carlo and exact success, late gains against the optimum's and the
   fitted process noise (the truth is 0).

Writes ``OUT/results.json``, ``OUT/em_optimum.md`` (the tables) and ``OUT/em_optimum.png``, and
with ``--doc DIR`` the same document and figure in ``DIR``, stamped with the revision and date;
the real-loop runs resume per coordinates, start and seed (``OUT/<coordinates>/<start>_seed<N>/``)
and run on a process pool.

Usage::

    python examples/em_optimum.py [--out results/em_optimum] [--seeds 3] [--jobs 2] [--doc docs] [--quick]
"""

from __future__ import annotations

import argparse
import datetime
import os
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from emgps_casadi.config import load_task
from emgps_casadi.envs import drift_controller
from emgps_casadi.dynamics import DynamicsSettings
from emgps_casadi.dynamics.exact import exact_model
from emgps_casadi.em import EMSettings, EMTrajectoryOptimizer
from emgps_casadi.em.settings import NEWTON_COORDINATES, NEWTON_SOLVERS
from emgps_casadi.dynamics.settings import FIT_ACTIONS
from emgps_casadi.envs import PointMass
from emgps_casadi.evaluation.plots import plot_em_against_references
from emgps_casadi.files import git_revision, write_json
from emgps_casadi.evaluation.success_test import success
from emgps_casadi.rollouts import sample_rollouts
from emgps_casadi.evaluation.yardsticks import exact_model_optimum, expected_cost, noise_blind_lqr

ROOT = Path(__file__).resolve().parents[1]


def starts(task, condition: int = 0):
    """The two initial controllers: the noise-blind LQR (Σ at EM's floor) and the drift start (Σ = 0.5 I)."""
    return {"lqr": noise_blind_lqr(task, condition).controller, "drift": drift_controller(task, variance=0.5)}


def exact_model_part(task, iterations: dict, n_success: int, coordinates=("both",), em_options=None) -> dict:
    """Return per start and step rule the per-iteration expected cost, success and late gains on the exact model.

    The Newton rule runs in each of ``coordinates`` (keys ``start/newton`` for the first, the
    default, and ``start/newton-<coordinates>`` for the others).
    """
    env = PointMass(task)
    oracle = exact_model_optimum(task, 0)
    out = {"oracle": {"expected_cost": oracle.expected_cost,
                      "late_gain": float(-oracle.controller.F[-2, 0, 0]),
                      "success": float(success(sample_rollouts(env, oracle.controller, [0], n_success, seed=99)).mean())}}
    model = exact_model(task, 0)
    for start, ctl0 in starts(task).items():
        rules = [("newton" if i == 0 else f"newton-{c}", EMSettings(newton_coordinates=c, **(em_options or {})))
                 for i, c in enumerate(coordinates)] + [("paper", EMSettings.paper())]
        for rule, settings in rules:
            opt = EMTrajectoryOptimizer(task.make_cost(), settings)
            ctl, rows = ctl0, []
            t0 = time.perf_counter()
            for i in range(iterations[start] + 1):
                rows.append({"iteration": i, "expected_cost": expected_cost(task, ctl, 0),
                             "late_gain": float(-ctl.F[-2, 0, 0]), "late_gain_y": float(-ctl.F[-2, 1, 1]),
                             "success": float(success(sample_rollouts(env, ctl, [0], n_success, seed=99)).mean()),
                             "seconds": time.perf_counter() - t0})
                if i < iterations[start]:
                    ctl, _ = opt.fit(model, ctl, iterations=1)
            out[f"{start}/{rule}"] = rows
            print(f"exact model, {start} start, {rule}: {rows[0]['expected_cost']:.2f} -> {rows[-1]['expected_cost']:.2f}"
                  f" (optimum {oracle.expected_cost:.2f}), success {rows[-1]['success']:.0%}")
    return out


LATE_STEPS = slice(-5, -1)
"""The late gains ``F₂₅ … F₂₈`` (1-based; the last one acts on the tested action) that the success test hinges on."""


def late_gain_error(ctl, optimum) -> float:
    """Return ``max_k ‖F_k − F*_k‖ / ‖F*_k‖`` over the late steps: the relative distance to the optimum's gains."""
    F, ref = ctl.F[LATE_STEPS], optimum.F[LATE_STEPS]
    return float(np.max(np.linalg.norm(F - ref, axis=(1, 2)) / np.linalg.norm(ref, axis=(1, 2))))


def run_cell(task_path: str, coordinates: str, start: str, seed: int, iterations: int, conditions, eval_rollouts: int,
             dynamics: dict, folder: str, em_options=None) -> dict:
    """One real-loop run (resumable in ``folder``): its records and, per condition, the last controller's late gains."""
    from threadpoolctl import threadpool_limits

    task = load_task(task_path)
    # the system's own EM settings (the point mass's step guard), as `emgps em` runs
    settings = EMSettings.for_task(task, seed=seed, evaluation_rollouts=eval_rollouts, newton_coordinates=coordinates,
                                   **(em_options or {}))
    opt = EMTrajectoryOptimizer(task.make_cost(), settings)
    ctl0 = [starts(task, c)[start] for c in conditions]
    t0 = time.perf_counter()
    with threadpool_limits(limits=1):
        controllers, records = opt.run(PointMass(task), ctl0, iterations, conditions=conditions,
                                       dynamics_settings=DynamicsSettings.from_dict(dynamics), out_dir=Path(folder))
    final = {}
    for c, ctl in zip(conditions, controllers):
        optimum = exact_model_optimum(task, c).controller
        final[str(c)] = {"late_gain_error": late_gain_error(ctl, optimum),
                         "tested_gain": ctl.F[-2].tolist(), "tested_gain_optimum": optimum.F[-2].tolist()}
    return {"coordinates": coordinates, "start": start, "seed": seed, "records": [r.__dict__ for r in records],
            "final": final, "seconds": time.perf_counter() - t0}


class _InProcess:
    """The executor interface, run at once in this process."""

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False

    def submit(self, fn, *args):
        from concurrent.futures import Future

        fut = Future()
        fut.set_result(fn(*args))
        return fut


def real_loop_part(task_path, iterations: dict, seeds: list[int], out: Path, conditions, eval_rollouts: int,
                   dynamics, coordinates=("both",), jobs: int = 2, em_options=None) -> dict:
    """Return per coordinates and start the runs of every seed (each resumable in its own folder)."""
    cells = [(c, start, seed) for c in coordinates for start in ("lqr", "drift") for seed in seeds]
    runs: dict = {c: {"lqr": [], "drift": []} for c in coordinates}
    args = [(str(task_path), c, start, seed, iterations[start], conditions, eval_rollouts, dynamics.to_dict(),
             str(out / c / f"{start}_seed{seed}"), em_options) for c, start, seed in cells]
    # one job runs in this process (a module loaded from its path cannot be sent to workers)
    pool = ProcessPoolExecutor(max_workers=jobs) if jobs > 1 else None
    with pool or _InProcess() as executor:
        for fut in [executor.submit(run_cell, *a) for a in args]:
            run = fut.result()
            runs[run["coordinates"]][run["start"]].append(run)
            last = [r for r in run["records"] if r["iteration"] == iterations[run["start"]]]
            print(f"true system, {run['coordinates']} coordinates, {run['start']} start, seed {run['seed']}: "
                  + ", ".join(f"c{r['condition']} {r['true_cost']:.1f} ({r['success_rate']:.0%})" for r in last)
                  + f" in {run['seconds']:.0f} s", flush=True)
    return runs


def reference_success(task, conditions, n: int) -> dict:
    """Return per condition the success rates of the exact-model optimum and the noise-blind LQR on ``n`` rollouts."""
    env = PointMass(task)
    return {c: {name: float(success(sample_rollouts(env, ref.controller, [c], n, seed=98)).mean())
                for name, ref in (("oracle", exact_model_optimum(task, c)), ("lqr", noise_blind_lqr(task, c)))}
            for c in conditions}


def _last(run, iterations, c):
    return next(r for r in run["records"] if r["iteration"] == iterations and r["condition"] == c)


def _fitted_q(run, c, positions=slice(0, 2)):
    """The last fit's process-noise variance of the positions (mean over them), for condition ``c``."""
    fits = [r["fit_report"] for r in run["records"] if r["condition"] == c and r.get("fit_report")]
    q = fits[-1].get("process_noise") if fits else None
    return None if q is None else float(np.mean(q[positions]))


def summary(runs: dict, iterations: dict) -> list[dict]:
    """Per coordinates and start: the criteria of the flat-directions question over seeds and conditions."""
    out = []
    for coords, by_start in runs.items():
        for start, seeds in by_start.items():
            if not seeds:
                continue
            conditions = sorted({r["condition"] for r in seeds[0]["records"]})
            cells = [(run, c) for run in seeds for c in conditions]
            last = [_last(run, iterations[start], c) for run, c in cells]
            excess = [r["true_cost"] / r["reference"]["oracle"] - 1 for r in last]
            succ = [r["success_rate"] for r in last]
            exact = [r["success_probability"] for r in last if r.get("success_probability") is not None]
            gains = [run["final"][str(c)]["late_gain_error"] for run, c in cells]
            qs = [q for q in (_fitted_q(run, c) for run, c in cells) if q is not None]
            out.append({"coordinates": coords, "start": start, "iteration": iterations[start], "seeds": len(seeds),
                        "cells": len(cells), "max_excess": float(max(excess)),
                        "within_1pct": int(sum(e <= 0.01 for e in excess)),
                        "gains_within_30pct": int(sum(g <= 0.3 for g in gains)), "median_gain_error": float(np.median(gains)),
                        "mean_success": float(np.mean(succ)), "min_success": float(min(succ)),
                        "mean_exact_success": float(np.mean(exact)) if exact else None,
                        "min_exact_success": float(min(exact)) if exact else None,
                        "median_fitted_q_pos": float(np.median(qs)) if qs else None,
                        "diverged": int(sum(not np.isfinite(r["true_cost"]) or r["true_cost"] > 1e4 for r in last))})
    return out


def tables(exact: dict, runs: dict, iterations: dict, reference_success: dict | None = None) -> str:
    lines = []
    rows = summary(runs, iterations)
    if rows:
        lines += ["## Summary: the true system's last iteration, every seed and condition", "",
                  "| coordinates | start | iteration | seeds | cost within 1 % of the optimum | worst excess | "
                  "late gains within 30 % | median late-gain error | success (mean, worst) | exact success "
                  "(mean, worst) | fitted Q_pos (median) |", "|---" * 11 + "|"]
        for r in rows:
            ex = "–" if r["mean_exact_success"] is None else \
                f"{100 * r['mean_exact_success']:.0f} %, {100 * r['min_exact_success']:.0f} %"
            q = "–" if r["median_fitted_q_pos"] is None else f"{r['median_fitted_q_pos']:.1e}"
            lines.append(f"| {r['coordinates']} | {r['start']} | {r['iteration']} | {r['seeds']} | "
                         f"{r['within_1pct']}/{r['cells']} | {100 * r['max_excess']:+.2f} % | "
                         f"{r['gains_within_30pct']}/{r['cells']} | {100 * r['median_gain_error']:.0f} % | "
                         f"{100 * r['mean_success']:.0f} %, {100 * r['min_success']:.0f} % | {ex} | {q} |")
        if reference_success:
            lines += ["", "Success of the yardsticks on the same test (Monte Carlo): " + ", ".join(
                f"c{c}: optimum {100 * v['oracle']:.0f} %, noise-blind LQR {100 * v['lqr']:.0f} %"
                for c, v in reference_success.items()) + ". The true process noise is 0."]
        lines.append("")
    if exact:
        lines += ["## EM on the exact model (no refit), condition [0, 5]", "",
                  f"Optimum: expected cost {exact['oracle']['expected_cost']:.2f}, late gain "
                  f"{exact['oracle']['late_gain']:.3f}, success {exact['oracle']['success']:.0%}.", ""]
    for key, rows_ in exact.items():
        if key == "oracle":
            continue
        lines += [f"### {key}", "", "| iteration | expected cost | excess | late gain x | late gain y | success |",
                  "|---|---|---|---|---|---|"]
        for r in rows_:
            lines.append(f"| {r['iteration']} | {r['expected_cost']:.2f} | "
                         f"{100 * (r['expected_cost'] / exact['oracle']['expected_cost'] - 1):+.3f} % | "
                         f"{r['late_gain']:.3f} | {r.get('late_gain_y', float('nan')):.3f} | {r['success']:.0%} |")
        lines.append("")
    lines += ["## EM on the true system (refit every iteration, 10 rollouts per condition)", ""]
    for coords, by_start in runs.items():
        for start, seeds in by_start.items():
            if not seeds:
                continue
            conditions = sorted({r["condition"] for r in seeds[0]["records"]})
            head = "| iteration | " + " | ".join(f"cost c{c} (min–max) | success c{c} (min–max)" for c in conditions) + " |"
            lines += [f"### {coords} coordinates, {start} start, {len(seeds)} seeds", "", head,
                      "|---" * (1 + 2 * len(conditions)) + "|"]
            for i in range(iterations[start] + 1):
                cells = []
                for c in conditions:
                    v = [_last(run, i, c) for run in seeds]
                    cost = np.array([r["true_cost"] for r in v])
                    succ = 100 * np.array([r["success_rate"] for r in v])
                    cells += [f"{cost.mean():.1f} ({cost.min():.1f}–{cost.max():.1f})",
                              f"{succ.mean():.0f} % ({succ.min():.0f}–{succ.max():.0f})"]
                lines.append(f"| {i} | " + " | ".join(cells) + " |")
            ref = {r["condition"]: r["reference"] for r in seeds[0]["records"] if r.get("reference")}
            lines += ["", "Per seed at the last iteration (cost, success, exact success, late-gain error, fitted Q_pos): "
                      + "; ".join(f"seed {run['seed']} c{c}: {_last(run, iterations[start], c)['true_cost']:.1f}, "
                                  f"{100 * _last(run, iterations[start], c)['success_rate']:.0f} %, "
                                  + ("–" if _last(run, iterations[start], c).get("success_probability") is None else
                                     f"{100 * _last(run, iterations[start], c)['success_probability']:.0f} %")
                                  + f", {100 * run['final'][str(c)]['late_gain_error']:.0f} %, "
                                  + ("–" if _fitted_q(run, c) is None else f"{_fitted_q(run, c):.1e}")
                                  for run in seeds for c in conditions), "",
                      "Exact-model optimum / noise-blind LQR (expected cost): " + ", ".join(
                          f"c{c} {ref[c]['oracle']:.1f} / {ref[c]['lqr']:.1f}" for c in sorted(ref)), ""]
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--task", default=str(ROOT / "models" / "pointmass.toml"))
    ap.add_argument("--out", default="results/em_optimum")
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--jobs", type=int, default=min(2, os.cpu_count() or 1), help="worker processes of the real loop")
    ap.add_argument("--coordinates", default="both,raw",
                    help="the Newton step's coordinates to compare, the first the default "
                         f"(comma-separated, of {', '.join(NEWTON_COORDINATES)})")
    ap.add_argument("--skip-exact", action="store_true", help="only the true-system part")
    ap.add_argument("--newton-solver", default="dense", choices=NEWTON_SOLVERS,
                    help="how the Newton step is computed (EMSettings.newton_solver)")
    ap.add_argument("--newton-steps", type=int, default=None,
                    help="Newton steps per EM iteration (EMSettings.newton_steps; default: EMSettings')")
    ap.add_argument("--newton-gradient-tol", type=float, default=None,
                    help="stop the Newton steps at this scaled gradient norm (EMSettings.newton_gradient_tol)")
    ap.add_argument("--exploration-variance", type=float, default=None,
                    help="exploration floor of the rollouts the dynamics are fitted on (default: DynamicsSettings')")
    ap.add_argument("--process-noise-prior", type=float, default=None,
                    help="strength of the inverse-Wishart prior on the fitted process noise "
                         "(DynamicsSettings.process_noise_prior_strength; default: DynamicsSettings')")
    ap.add_argument("--process-noise-prior-scale", type=float, default=None,
                    help="the variance that prior shrinks the process noise towards "
                         "(DynamicsSettings.process_noise_prior_scale; default: DynamicsSettings')")
    ap.add_argument("--buffer-length", type=int, default=None,
                    help="iterations whose rollouts the dynamics fit pools (DynamicsSettings.buffer_length; "
                         "default: the task's)")
    ap.add_argument("--fit-actions", default=None, choices=FIT_ACTIONS,
                    help="the actions the dynamics are fitted on (DynamicsSettings.fit_actions; default: the task's)")
    ap.add_argument("--doc", default=None, help="also write DIR/em_optimum.md and DIR/em_optimum.png, stamped")
    ap.add_argument("--quick", action="store_true", help="1 seed, 1 condition, 1 iteration, 20 evaluation rollouts")
    args = ap.parse_args(argv)
    coordinates = tuple(c.strip() for c in args.coordinates.split(",") if c.strip())
    unknown = sorted(set(coordinates) - set(NEWTON_COORDINATES))
    if unknown or not coordinates:
        ap.error(f"--coordinates: unknown {unknown} (choose from {', '.join(NEWTON_COORDINATES)})")
    task = load_task(args.task)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if args.quick:
        iterations, seeds, conditions, n_eval, n_success = {"lqr": 1, "drift": 1}, [0], [0], 20, 50
        coordinates, args.jobs = coordinates[:1], 1
    else:
        iterations, seeds, conditions, n_eval, n_success = {"lqr": 9, "drift": 15}, list(range(args.seeds)), None, 100, 500
    t0 = time.perf_counter()
    em_options = {"newton_solver": args.newton_solver}
    for name in ("newton_steps", "newton_gradient_tol"):
        if getattr(args, name) is not None:
            em_options[name] = getattr(args, name)
    exact = {} if args.skip_exact else exact_model_part(task, iterations, n_success, coordinates, em_options)
    dynamics = DynamicsSettings.for_task(task)
    if args.exploration_variance is not None:
        dynamics = dynamics.replace(exploration_variance=args.exploration_variance)
    if args.process_noise_prior is not None:
        dynamics = dynamics.replace(process_noise_prior_strength=args.process_noise_prior)
    if args.process_noise_prior_scale is not None:
        dynamics = dynamics.replace(process_noise_prior_scale=args.process_noise_prior_scale)
    if args.fit_actions is not None:
        dynamics = dynamics.replace(fit_actions=args.fit_actions)
    if args.buffer_length is not None:
        dynamics = dynamics.replace(buffer_length=args.buffer_length)
    conditions = conditions or list(range(len(task.conditions)))
    runs = real_loop_part(args.task, iterations, seeds, out, conditions, n_eval, dynamics, coordinates, args.jobs,
                          em_options)
    ref_success = reference_success(task, conditions, n_success)
    data = {"exact_model": exact, "true_system": runs, "iterations": iterations, "reference_success": ref_success,
            "dynamics": dynamics.to_dict(), "newton_solver": args.newton_solver, "em_options": em_options,
            "newton": {k: getattr(EMSettings.for_task(task, **em_options), k) for k in ("newton_steps", "newton_gradient_tol")},
            "step_guard": EMSettings.for_task(task).revert_on_rise,
            "summary": summary(runs, iterations), "git_revision": git_revision(),
            "date": datetime.date.today().isoformat(), "seconds": time.perf_counter() - t0}
    write_json(out / "results.json", data)
    targets = [out] + ([Path(args.doc)] if args.doc else [])
    for target in targets:
        target.mkdir(parents=True, exist_ok=True)
        (target / "em_optimum.md").write_text(document(data))
        fig = plot_em_against_references(
            {f"{start} start": [run["records"] for run in by_start] for start, by_start in runs[coordinates[0]].items()},
            title=f"{task.name}: EM (newton step, {coordinates[0]} coordinates) on the true system",
            reference_success=ref_success)
        fig.savefig(target / "em_optimum.png", dpi=100)
    print(f"results in {out}/ (results.json, em_optimum.md, em_optimum.png)"
          + (f"; written {args.doc}/em_optimum.md" if args.doc else ""))
    return 0


def document(data: dict) -> str:
    """The whole document, from the results: a stamp, the summary and the tables."""
    its = data["iterations"]
    head = ["# Does EM reach the exact-model optimum? (SPEC §7b)", "",
            f"Generated by `examples/em_optimum.py` at revision `{data['git_revision']}` on {data['date']} "
            f"({data['seconds'] / 60:.0f} min on this machine). EM with the Newton step rule on the point mass, "
            f"from the noise-blind LQR ({its['lqr']} iterations) and the drift start ({its['drift']}), on the exact "
            "model (no refit) and on the true system (refit every iteration, judged on 100 fresh rollouts and by "
            "the exact success probability of the local controller on the true linear model). Late gains: "
            "`F₂₅ … F₂₈` (1-based; `F₂₈` acts on the tested action), error `max_k ‖F_k − F*_k‖ / ‖F*_k‖` against "
            "the exact-model optimum `F*`. Coordinates: `EMSettings.newton_coordinates`. The Newton step computed "
            f"`{data.get('newton_solver', 'dense')}` (`EMSettings.newton_solver`)"
            + "".join(f", `{k} = {v:g}`" for k, v in data.get("newton", {}).items())
            + " (the system's or these flags'). Prior on the fitted process noise: strength "
            f"{data.get('dynamics', {}).get('process_noise_prior_strength', 0.0):g}, scale "
            f"{data.get('dynamics', {}).get('process_noise_prior_scale', 1e-6):g} "
            "(`DynamicsSettings.process_noise_prior_strength`, `_scale`; strength 0: the maximum-likelihood fit); "
            f"the dynamics fitted on the {data.get('dynamics', {}).get('fit_actions', 'planned')} actions "
            "(`DynamicsSettings.fit_actions`) of the last "
            f"{data.get('dynamics', {}).get('buffer_length', 5)} iterations (`DynamicsSettings.buffer_length`). "
            "EM's step guard "
            f"(`EMSettings.revert_on_rise`, the system's default) {'on' if data.get('step_guard') else 'off'} on the true "
            "system.", ""]
    return "\n".join(head) + "\n" + tables(data["exact_model"], data["true_system"], its, data["reference_success"])


if __name__ == "__main__":
    raise SystemExit(main())
