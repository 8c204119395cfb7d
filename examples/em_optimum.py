"""Study: does EM reach the exact-model optimum (SPEC §7b)?

Two parts, both judged by the paper's success test and the expected / true cost-to-go beside
the exact-model optimum ("oracle") and the noise-blind LQR (SPEC §10):

1. **Exact model, no refit.** EM on the exact linear point mass from the noise-blind LQR and from
   the weak drift controller, with the default ``"newton"`` step rule and the paper's
   iteration: expected cost (closed form), simulated success and the late gains per iteration.
2. **True system, with refits.** The real loop (sample 10 rollouts per condition, refit the
   dynamics with the true states latent, one EM iteration, evaluate on 100 fresh rollouts) from
   both starts over several seeds.

Writes ``OUT/results.json``, ``OUT/em_optimum.md`` (the tables) and ``OUT/em_optimum.png``; the
real-loop runs resume per start and seed (``OUT/<start>_seed<N>/``).

Usage::

    python examples/em_optimum.py [--out results/em_optimum] [--seeds 3] [--quick]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from emgps_casadi.config import load_task
from emgps_casadi.envs import drift_controller
from emgps_casadi.dynamics import DynamicsSettings
from emgps_casadi.dynamics.exact import exact_model
from emgps_casadi.em import EMSettings, EMTrajectoryOptimizer
from emgps_casadi.envs import PointMass
from emgps_casadi.evaluation.plots import plot_em_against_references
from emgps_casadi.files import write_json
from emgps_casadi.metrics import success
from emgps_casadi.rollouts import sample_rollouts
from emgps_casadi.trajopt.reference import exact_model_optimum, expected_cost, noise_blind_lqr

ROOT = Path(__file__).resolve().parents[1]


def starts(task, condition: int = 0):
    """The two initial controllers: the noise-blind LQR (Σ at EM's floor) and the drift start (Σ = 0.5 I)."""
    return {"lqr": noise_blind_lqr(task, condition).controller, "drift": drift_controller(task, variance=0.5)}


def exact_model_part(task, iterations: dict, n_success: int) -> dict:
    """Return per start and step rule the per-iteration expected cost, success and late gains on the exact model."""
    env = PointMass(task)
    oracle = exact_model_optimum(task, 0)
    out = {"oracle": {"expected_cost": oracle.expected_cost,
                      "late_gain": float(-oracle.controller.F[-2, 0, 0]),
                      "success": float(success(sample_rollouts(env, oracle.controller, [0], n_success, seed=99)).mean())}}
    model = exact_model(task, 0)
    for start, ctl0 in starts(task).items():
        for rule, settings in (("newton", EMSettings()), ("paper", EMSettings.paper())):
            opt = EMTrajectoryOptimizer(task.make_cost(), settings)
            ctl, rows = ctl0, []
            t0 = time.perf_counter()
            for i in range(iterations[start] + 1):
                rows.append({"iteration": i, "expected_cost": expected_cost(task, ctl, 0),
                             "late_gain": float(-ctl.F[-2, 0, 0]),
                             "success": float(success(sample_rollouts(env, ctl, [0], n_success, seed=99)).mean()),
                             "seconds": time.perf_counter() - t0})
                if i < iterations[start]:
                    ctl, _ = opt.fit(model, ctl, iterations=1)
            out[f"{start}/{rule}"] = rows
            print(f"exact model, {start} start, {rule}: {rows[0]['expected_cost']:.2f} -> {rows[-1]['expected_cost']:.2f}"
                  f" (optimum {oracle.expected_cost:.2f}), success {rows[-1]['success']:.0%}")
    return out


def real_loop_part(task, iterations: dict, seeds: list[int], out: Path, conditions, eval_rollouts: int,
                   dynamics=None) -> dict:
    """Return per start the loop records of every seed (each run resumable in its own folder)."""
    env = PointMass(task)
    runs = {}
    for start in ("lqr", "drift"):
        runs[start] = []
        for seed in seeds:
            settings = EMSettings(seed=seed, evaluation_rollouts=eval_rollouts)
            opt = EMTrajectoryOptimizer(task.make_cost(), settings)
            ctl0 = [starts(task, c)[start] for c in conditions]
            t0 = time.perf_counter()
            _, records = opt.run(env, ctl0, iterations[start], conditions=conditions, dynamics_settings=dynamics,
                                 out_dir=out / f"{start}_seed{seed}", progress=True)
            rows = [r.__dict__ for r in records]
            runs[start].append(rows)
            last = [r for r in rows if r["iteration"] == iterations[start]]
            print(f"true system, {start} start, seed {seed}: " + ", ".join(
                f"c{r['condition']} {r['true_cost']:.1f} ({r['success_rate']:.0%})" for r in last)
                + f" in {time.perf_counter() - t0:.0f} s")
    return runs


def reference_success(task, conditions, n: int) -> dict:
    """Return per condition the success rates of the exact-model optimum and the noise-blind LQR on ``n`` rollouts."""
    env = PointMass(task)
    return {c: {name: float(success(sample_rollouts(env, ref.controller, [c], n, seed=98)).mean())
                for name, ref in (("oracle", exact_model_optimum(task, c)), ("lqr", noise_blind_lqr(task, c)))}
            for c in conditions}


def tables(exact: dict, runs: dict, iterations: dict) -> str:
    lines = []
    if exact:
        lines += ["## EM on the exact model (no refit), condition [0, 5]", "",
                  f"Optimum: expected cost {exact['oracle']['expected_cost']:.2f}, late gain "
                  f"{exact['oracle']['late_gain']:.3f}, success {exact['oracle']['success']:.0%}.", ""]
    for key, rows in exact.items():
        if key == "oracle":
            continue
        lines += [f"### {key}", "", "| iteration | expected cost | excess | late gain | success |", "|---|---|---|---|---|"]
        for r in rows:
            lines.append(f"| {r['iteration']} | {r['expected_cost']:.2f} | "
                         f"{100 * (r['expected_cost'] / exact['oracle']['expected_cost'] - 1):+.2f} % | "
                         f"{r['late_gain']:.3f} | {r['success']:.0%} |")
        lines.append("")
    lines += ["## EM on the true system (refit every iteration, 10 rollouts per condition)", ""]
    for start, seeds in runs.items():
        conditions = sorted({r["condition"] for r in seeds[0]})
        head = "| iteration | " + " | ".join(f"cost c{c} (min–max) | success c{c} (min–max)" for c in conditions) + " |"
        lines += [f"### {start} start, {len(seeds)} seeds", "", head, "|---" * (1 + 2 * len(conditions)) + "|"]
        for i in range(iterations[start] + 1):
            cells = []
            for c in conditions:
                v = [next(r for r in run if r["iteration"] == i and r["condition"] == c) for run in seeds]
                cost = np.array([r["true_cost"] for r in v])
                succ = 100 * np.array([r["success_rate"] for r in v])
                cells += [f"{cost.mean():.1f} ({cost.min():.1f}–{cost.max():.1f})",
                          f"{succ.mean():.0f} % ({succ.min():.0f}–{succ.max():.0f})"]
            lines.append(f"| {i} | " + " | ".join(cells) + " |")
        ref = {r["condition"]: r["reference"] for r in seeds[0] if r.get("reference")}
        lines += ["", "Exact-model optimum / noise-blind LQR (expected cost): " + ", ".join(
            f"c{c} {ref[c]['oracle']:.1f} / {ref[c]['lqr']:.1f}" for c in sorted(ref)), ""]
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--task", default=str(ROOT / "models" / "pointmass.toml"))
    ap.add_argument("--out", default="results/em_optimum")
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--skip-exact", action="store_true", help="only the true-system part")
    ap.add_argument("--exploration-variance", type=float, default=None,
                    help="exploration floor of the rollouts the dynamics are fitted on (default: DynamicsSettings')")
    ap.add_argument("--quick", action="store_true", help="1 seed, 1 condition, 1 iteration, 20 evaluation rollouts")
    args = ap.parse_args(argv)
    task = load_task(args.task)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if args.quick:
        iterations, seeds, conditions, n_eval, n_success = {"lqr": 1, "drift": 1}, [0], [0], 20, 50
    else:
        iterations, seeds, conditions, n_eval, n_success = {"lqr": 9, "drift": 15}, list(range(args.seeds)), None, 100, 500
    exact = {} if args.skip_exact else exact_model_part(task, iterations, n_success)
    dynamics = DynamicsSettings.for_task(task)
    if args.exploration_variance is not None:
        dynamics = dynamics.replace(exploration_variance=args.exploration_variance)
    runs = real_loop_part(task, iterations, seeds, out, conditions or list(range(len(task.conditions))), n_eval,
                          dynamics)
    ref_success = reference_success(task, conditions or list(range(len(task.conditions))), n_success)
    write_json(out / "results.json", {"exact_model": exact, "true_system": runs, "iterations": iterations,
                                      "reference_success": ref_success})
    (out / "em_optimum.md").write_text(tables(exact, runs, iterations))
    fig = plot_em_against_references({f"{k} start": v for k, v in runs.items()},
                                     title=f"{task.name}: EM (newton step) on the true system",
                                     reference_success=ref_success)
    fig.savefig(out / "em_optimum.png", dpi=100)
    print(f"results in {out}/ (results.json, em_optimum.md, em_optimum.png)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
