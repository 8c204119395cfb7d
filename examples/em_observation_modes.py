"""Study: which observation mode (SPEC §6) lowers the true cost-to-go in the real EM loop?

For each mode, the real loop runs on the noisy point mass from a deliberately weak controller
(zero feedback, a feed-forward that drifts to the target by the last step, Σ = 0.5·I): every
iteration samples S rollouts per condition, refits the dynamics with the true states latent,
runs EM and measures the controller on fresh rollouts of the true system.

Writes ``OUT/results.json`` (every record) and ``OUT/em_observation_modes.md`` (the tables);
runs are resumable per mode (``OUT/<mode>/``).

Usage::

    python examples/em_observation_modes.py [--out results/em_modes] [--iterations 9] [--quick]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from emgps_casadi.config import load_task
from emgps_casadi.em import OBSERVATION_MODES, EMSettings, EMTrajectoryOptimizer
from emgps_casadi.em.settings import STEP_RULES
from emgps_casadi.envs import PointMass, drift_controller

ROOT = Path(__file__).resolve().parents[1]


def markdown_table(mode: str, records: list[dict], conditions: list[int]) -> str:
    its = sorted({r["iteration"] for r in records})
    head = ("| iteration | " + " | ".join(f"cost c{c}" for c in conditions) + " | mean cost | "
            + " | ".join(f"success c{c}" for c in conditions) + " | distance at x_K | Σ tr Σ |")
    rows = [head, "|" + "---|" * (2 * len(conditions) + 4)]
    for i in its:
        rs = [r for r in records if r["iteration"] == i]
        by_c = {r["condition"]: r for r in rs}
        costs = [by_c[c]["true_cost"] for c in conditions]
        cells = [f"{by_c[c]['true_cost']:.0f} ± {by_c[c]['true_cost_se']:.0f}" for c in conditions]
        rows.append(
            f"| {i} | " + " | ".join(cells) + f" | {np.mean(costs):.0f} | "
            + " | ".join(f"{100 * by_c[c].get('success_rate', float('nan')):.0f} %" for c in conditions) + " | "
            f"{np.mean([by_c[c]['final_distance'] for c in conditions]):.2f} | "
            f"{np.mean([by_c[c]['trace_sum'] for c in conditions]):.2f} |"
        )
    return f"### mode `{mode}`\n\n" + "\n".join(rows) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--task", default=str(ROOT / "models" / "pointmass.toml"))
    ap.add_argument("--out", default="results/em_modes")
    ap.add_argument("--iterations", type=int, default=9)
    ap.add_argument("--rollouts", type=int, default=10, help="S, rollouts per condition and iteration")
    ap.add_argument("--eval-rollouts", type=int, default=100)
    ap.add_argument("--modes", nargs="+", default=list(OBSERVATION_MODES), choices=OBSERVATION_MODES)
    ap.add_argument("--step-rule", default=EMSettings.step_rule, choices=STEP_RULES)
    ap.add_argument("--covariance-update", default=None, help="default: shrink (newton) or information (paper)")
    ap.add_argument("--inner-iterations", type=int, default=1)
    ap.add_argument("--cost-weight", type=float, default=EMSettings.cost_weight, help="λ - 1 of the quadratic mode")
    ap.add_argument("--latent", default=EMSettings.latent, choices=("state", "state-action"))
    ap.add_argument("--noise-aware", action=argparse.BooleanOptionalAction, default=EMSettings.noise_aware,
                    help="model the controller acting on measured states (default on)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--quick", action="store_true", help="2 iterations, 1 condition, 20 evaluation rollouts")
    args = ap.parse_args(argv)

    task = load_task(args.task)
    env = PointMass(task)
    conditions = list(range(len(task.conditions)))
    if args.quick:
        args.iterations, args.eval_rollouts, conditions = 2, 20, [0]
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    ctl0 = drift_controller(task, variance=0.5)
    results, tables = {}, []
    for mode in args.modes:
        preset = EMSettings.paper if args.step_rule == "paper" else EMSettings
        extra = {} if args.covariance_update is None else {"covariance_update": args.covariance_update}
        settings = preset(
            mode=mode, rollouts_per_condition=args.rollouts, **extra,
            evaluation_rollouts=args.eval_rollouts, inner_iterations=args.inner_iterations, seed=args.seed,
            cost_weight=args.cost_weight, latent=args.latent, noise_aware=args.noise_aware,
        )
        opt = EMTrajectoryOptimizer(env.cost, settings)
        t0 = time.perf_counter()
        _, records = opt.run(env, ctl0, args.iterations, conditions=conditions, out_dir=out / mode, progress=True)
        recs = [r.__dict__ for r in records]
        results[mode] = {"settings": settings.to_dict(), "records": recs, "seconds": time.perf_counter() - t0}
        tables.append(markdown_table(mode, recs, conditions))
        print(tables[-1])
    tmp = out / "results.json.tmp"
    tmp.write_text(json.dumps(results, indent=1))
    tmp.replace(out / "results.json")
    final = {m: np.mean([r["true_cost"] for r in results[m]["records"] if r["iteration"] == args.iterations])
             for m in results}
    start = np.mean([r["true_cost"] for r in results[args.modes[0]]["records"] if r["iteration"] == 0])
    summary = "\n".join(f"- `{m}`: {start:.0f} → {final[m]:.0f} ({100 * (final[m] / start - 1):+.0f} %)" for m in final)
    doc = (
        f"## EM observation modes on the noisy point mass\n\n"
        f"Task `{task.name}`, ϖ = {task.noise.variance}, K = {task.horizon}, S = {args.rollouts} rollouts per "
        f"condition and iteration, {args.iterations} iterations, step rule `{args.step_rule}`, covariance update `{settings.covariance_update}`, "
        f"{args.inner_iterations} EM iteration(s) per fitted model, cost_weight λ-1 = {args.cost_weight}, "
        f"latent `{args.latent}`, noise-aware closed loop {'on' if args.noise_aware else 'off'}, true cost-to-go = mean over "
        f"{args.eval_rollouts} fresh rollouts (± standard error), seed {args.seed}.\n\n"
        f"Mean true cost-to-go over the conditions, first → last iteration:\n\n{summary}\n\n" + "\n".join(tables)
    )
    (out / "em_observation_modes.md").write_text(doc)
    print(f"results in {out}/ (results.json, em_observation_modes.md)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
