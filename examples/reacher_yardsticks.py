"""Study: the Reacher's yardsticks from the simulator's derivatives (SPEC §12).

On a few conditions (arm at ``q0``, one target behind the start) and measurement noises ϖ,
runs noise-aware iLQG and noise-blind iLQR (:func:`~emgps_casadi.evaluation.reacher_yardsticks.reacher_yardsticks`,
each the better of PD starts towards both elbow solutions) and judges both by Monte Carlo on
the environment, the controller acting on ``x̃``: mean cost ± s.e. beside the predicted
(closed-form) expected cost, Reacher-v5's own return, the success rate (fingertip within
0.02 m of the target at ``x_{K−1}``, ``‖u_{K−2}‖ ≤ 0.2``), clipped torques and elbow-limit
steps. Cost ``Σ‖p − t‖² + 1e-3‖u‖²`` plus ``10‖p_K − t‖² + 1e-3‖q̇_K‖²``, ``K = 50``.

Two checks of SPEC §12's prototype findings beside it (at the first ϖ): noise-blind iLQR from
``u = 0`` (targets behind the start: the elbow limit), and both variants without the box rows.

Writes ``OUT/results.json`` and ``OUT/reacher_yardsticks.md``, stamped with the git revision
and the date.

Usage::

    python examples/reacher_yardsticks.py [--out results/reacher_yardsticks] [--rollouts 200]
        [--noises 1e-2 1e-3] [--quick]
"""

from __future__ import annotations

import argparse
import datetime
import time
from pathlib import Path

import numpy as np

from emgps_casadi.envs.reacher import ReacherCondition, ReacherCost
from emgps_casadi.evaluation.reacher_yardsticks import (
    ReacherPlant,
    evaluate,
    inverse_kinematics,
    pd_policy,
    reacher_yardsticks,
)
from emgps_casadi.files import git_revision, write_json
from emgps_casadi.trajopt.ilqg import ilqg

ROOT = Path(__file__).resolve().parents[1]
Q0 = (0.0, 0.0)  # the arm straight along +x: the fingertip at (0.21, 0)
TARGETS = {"front-left": (0.12, 0.12), "right": (0.05, -0.15), "behind": (-0.15, 0.05)}


def extra_checks(system, cond, noise, rollouts, seed, ys) -> dict:
    """iLQR from ``u = 0`` (its planned cost and elbow) and both variants without the box rows."""
    zero = ilqg(system, np.zeros((system.K, 2)), noise, plan_noise=0.0)
    out = {"ilqr_from_zero": {"planned_cost": zero.planned_cost, "iterations": zero.info["iterations"],
                              "max_abs_elbow": float(np.abs(zero.states[:, 1]).max()),
                              "elbow_limit": float(max(abs(v) for v in system.derivatives.geometry.elbow_range))}}
    qs = inverse_kinematics(cond.target, system.derivatives.geometry, q1_near=float(cond.q0[0]))
    q = qs[0] if ys.noise_aware.info["start"] == "elbow+" else qs[-1]
    for variant, plan in (("noise_aware", noise), ("noise_blind", 0.0)):
        res = ilqg(system, pd_policy(q), noise, plan_noise=plan, box=False)
        ev = evaluate(res.controller, cond, noise, n_rollouts=rollouts, seed=seed, cost=system.cost).summary()
        out[f"{variant}_without_box"] = {"predicted_cost": res.expected_cost, "iterations": res.info["iterations"],
                                         **ev}
    return out


def run(noises, rollouts: int, targets: dict, seed: int = 0, extras: bool = True) -> dict:
    cost = ReacherCost(rho=1e-3, w_K=10.0, v_K=1e-3)
    rows = []
    for name, target in targets.items():
        cond = ReacherCondition(q0=Q0, target=target)
        system = ReacherPlant(cond, cost, horizon=50)
        for noise in noises:
            t0 = time.perf_counter()
            ys = reacher_yardsticks(cond, noise, cost=cost, system=system)
            seconds = time.perf_counter() - t0
            row = {"target_name": name, "target": list(target), "q0": list(Q0), "noise": noise,
                   "seconds_both_starts_both_variants": seconds, "starts": ys.starts}
            for variant, res in (("noise_aware", ys.noise_aware), ("noise_blind", ys.noise_blind)):
                ev = evaluate(res.controller, cond, noise, n_rollouts=rollouts, seed=seed, cost=cost)
                row[variant] = {
                    "predicted_cost": res.expected_cost, "planned_cost": res.planned_cost,
                    "iterations": res.info["iterations"], "converged": res.info["converged"],
                    "seconds": res.info["seconds"], "start": res.info["start"],
                    "clamped_rows": res.info["clamped"][-1] if res.info["clamped"] else 0,
                    "gain_norm_last_10": float(np.linalg.norm(res.controller.F[-10:], axis=(1, 2)).mean()),
                    "action_norm_K_minus_2": float(np.linalg.norm(res.actions[-2])),
                    **ev.summary()}
            if extras and noise == noises[0]:
                row["extras"] = extra_checks(system, cond, noise, rollouts, seed, ys)
            rows.append(row)
            print(f"{name:>10} ϖ={noise:g}: aware {row['noise_aware']['mean_cost']:.5f} "
                  f"({100 * row['noise_aware']['success_rate']:.0f} %), blind {row['noise_blind']['mean_cost']:.5f} "
                  f"({100 * row['noise_blind']['success_rate']:.0f} %), {seconds:.1f} s", flush=True)
    return {"revision": git_revision(), "date": datetime.date.today().isoformat(), "K": 50,
            "cost": {"rho": cost.rho, "w_K": cost.w_K, "v_K": cost.v_K}, "rollouts": rollouts, "seed": seed,
            "success": {"radius": 0.02, "action_radius": 0.2, "state": "x_{K-1}", "action": "u_{K-2}"},
            "rows": rows}


def markdown(res: dict) -> str:
    lines = ["# The Reacher's yardsticks (SPEC §12)", "",
             f"Generated by `examples/reacher_yardsticks.py` at revision `{res['revision']}` on {res['date']}. "
             f"K = {res['K']}, cost ρ = {res['cost']['rho']:g}, w_K = {res['cost']['w_K']:g}, "
             f"v_K = {res['cost']['v_K']:g}; {res['rollouts']} Monte-Carlo rollouts per controller on the "
             f"environment, the controller acting on x̃. Success: fingertip within 0.02 m of the target at "
             f"x_(K−1) and ‖u_(K−2)‖ ≤ 0.2. The arm starts at q0 = (0, 0).", "",
             "| target | ϖ | controller | predicted | MC cost ± s.e. | env return | success | clipped / rollout "
             "| limit steps | iters | time (s) |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for row in res["rows"]:
        for variant in ("noise_aware", "noise_blind"):
            r = row[variant]
            lines.append(f"| {row['target_name']} {tuple(row['target'])} | {row['noise']:g} | "
                         f"{variant.replace('_', '-')} ({r['start']}) | {r['predicted_cost']:.5f} | "
                         f"{r['mean_cost']:.5f} ± {r['se_cost']:.5f} | {r['mean_return']:.2f} | "
                         f"{100 * r['success_rate']:.0f} % | {r['clipped_per_rollout']:.1f} | "
                         f"{r['limit_steps_per_rollout']:.1f} | {r['iterations']} | {r['seconds']:.1f} |")
    lines += ["", "Cost gap (noise-blind − noise-aware) / noise-blind, Monte Carlo:", ""]
    for row in res["rows"]:
        a, b = row["noise_aware"]["mean_cost"], row["noise_blind"]["mean_cost"]
        lines.append(f"- {row['target_name']}, ϖ = {row['noise']:g}: {100 * (b - a) / b:.1f} %")
    extra = [row for row in res["rows"] if "extras" in row]
    if extra:
        lines += ["", "## Prototype checks (SPEC §12)", "",
                  "| target | ϖ | iLQR from u = 0: planned (from the PD start), largest elbow angle | "
                  "without box rows: noise-aware MC ± s.e., success | noise-blind MC ± s.e., success |",
                  "|---|---|---|---|---|"]
        for row in extra:
            x = row["extras"]
            z, a, b = x["ilqr_from_zero"], x["noise_aware_without_box"], x["noise_blind_without_box"]
            lines.append(f"| {row['target_name']} | {row['noise']:g} | {z['planned_cost']:.4f} "
                         f"({row['noise_blind']['planned_cost']:.4f}), {z['max_abs_elbow']:.2f} rad "
                         f"(limit ±{z['elbow_limit']:g}) | {a['mean_cost']:.5f} ± {a['se_cost']:.5f}, "
                         f"{100 * a['success_rate']:.0f} % | {b['mean_cost']:.5f} ± {b['se_cost']:.5f}, "
                         f"{100 * b['success_rate']:.0f} % |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", default=str(ROOT / "results" / "reacher_yardsticks"))
    parser.add_argument("--rollouts", type=int, default=200)
    parser.add_argument("--noises", type=float, nargs="+", default=[1e-2, 1e-3])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--quick", action="store_true", help="one target, one noise, 10 rollouts")
    parser.add_argument("--doc", default=None, help="also write the markdown here (docs/reacher_yardsticks.md)")
    args = parser.parse_args(argv)
    targets, noises, rollouts = TARGETS, args.noises, args.rollouts
    if args.quick:
        targets, noises, rollouts = {"behind": TARGETS["behind"]}, noises[:1], min(rollouts, 10)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    res = run(noises, rollouts, targets, seed=args.seed, extras=not args.quick)
    write_json(out / "results.json", res)
    text = markdown(res)
    (out / "reacher_yardsticks.md").write_text(text)
    if args.doc:
        Path(args.doc).parent.mkdir(parents=True, exist_ok=True)  # a missing folder is not a traceback after the run
        Path(args.doc).write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
