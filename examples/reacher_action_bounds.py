"""Study: why EM's controllers on the Reacher miss the success test, and the action bounds (SPEC §12).

EM's loop on ``models/reacher.toml`` (both training targets, from the PD start, the Reacher's EM
and dynamics defaults otherwise) in three configurations:

- ``planned``: the default, the dynamics fitted on the planned actions (as GPS);
- ``applied``: fitted on the actions the environment applied, clipped to the torque bounds;
- ``applied+clamped``: the same, and every EM step's mean action held inside the bounds
  (``EMSettings.clamp_to_action_bounds``, :mod:`emgps_casadi.em.action_box`).

Each final controller is judged on fresh rollouts of the true environment beside the noise-aware
iLQG: the cost-to-go, the success test and why the misses missed (the fingertip outside its
radius or the tested torque outside its ball), the feedback gain at the tested step
``‖F_{K−2}‖``, and what the last fit saw: the share of the learning actions the environment
clipped and the fitted process noise on the joint velocities (the median over the steps).

Writes ``OUT/<configuration>/seed<s>.json`` (a finished seed is read, not re-run), ``OUT/results.json``
and, with ``--doc DIR``, ``DIR/reacher_action_bounds.md`` (every figure from the results, stamped
with the git revision and the date).

    python examples/reacher_action_bounds.py [--out results/reacher_action_bounds] [--seeds 3]
        [--iterations 10] [--jobs 2] [--doc docs] [--quick]
"""

from __future__ import annotations

import argparse
import datetime
import json
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from emgps_casadi.config import load_task
from emgps_casadi.dynamics import DynamicsSettings
from emgps_casadi.em import EMSettings, EMTrajectoryOptimizer
from emgps_casadi.em.loop import EMStep
from emgps_casadi.files import git_revision, write_json
from emgps_casadi.learning_loop import run_loop
from emgps_casadi.rollouts import sample_rollouts
from emgps_casadi.tasks import system_of

ROOT = Path(__file__).resolve().parents[1]
TASK = ROOT / "models" / "reacher.toml"
CONFIGURATIONS = {
    "planned": ({}, {"fit_actions": "planned"}),
    "applied": ({}, {"fit_actions": "applied"}),
    "applied+clamped": ({"clamp_to_action_bounds": True}, {"fit_actions": "applied"}),
}
DIAGNOSTIC_ROLLOUTS = 200


def judge(system, env, controller, condition: int, n: int, seed: int) -> dict:
    """The controller on ``n`` fresh rollouts: success, the misses by cause, ‖u_{K−2}‖ and ‖F_{K−2}‖."""
    traj = sample_rollouts(env, controller, [condition], n, seed=seed)
    test, tested = system.success_test(), system.tested_action()
    far = test.distance(traj) > test.radius
    du = traj.applied[:, tested.step] - tested.center
    loud = np.einsum("ni,ij,nj->n", du, tested.metric, du) > 1.0
    return {"cost": float(traj.costs.sum(axis=1).mean()), "success": float(test.passes(traj).mean()),
            "distance_misses": float(far.mean()), "torque_misses": float(loud.mean()),
            "tested_action_norm": float(np.linalg.norm(du, axis=1).mean()),
            "tested_gain_norm": float(np.linalg.norm(controller.F[tested.step]))}


def run_seed(task, configuration: str, seed: int, iterations: int, rollouts: int, out: str) -> dict:
    """One EM run on every condition in one configuration; the final controllers judged (a dict)."""
    path = Path(out) / configuration / f"seed{seed}.json"
    if path.exists():
        return json.loads(path.read_text())
    t0 = time.perf_counter()
    system, env = system_of(task), system_of(task).make_env()
    em_changes, dyn_changes = CONFIGURATIONS[configuration]
    settings = EMSettings.for_task(task, seed=seed, rollouts_per_condition=rollouts, **em_changes)
    dyn = DynamicsSettings.for_task(task).replace(**dyn_changes)
    conditions = list(range(len(task.conditions)))
    ctl0 = [system.initial_controller("drift", system.initial_variance, c) for c in conditions]
    step = EMStep(EMTrajectoryOptimizer(system.cost(0), settings, cost_channel=dyn.cost_channel), env, ctl0, dyn)
    clipped = {}
    run_loop(step, iterations, None, False, lambda i, ctls, rolls: clipped.update(
        {c: float(np.mean(t.applied != t.actions)) for c, t in rolls.items()}), seed=settings.seed)
    rows = []
    for j, c in enumerate(conditions):
        final = next(r for r in step.records if r.iteration == iterations and r.condition == c)
        ref = final.reference or {}
        Q = step.fitters[j].model_.Sigma_P[:, :task.nx, :task.nx]
        velocity_noise = float(np.median(np.mean(np.diagonal(Q, axis1=1, axis2=2)[:, 2:4], axis=1)))
        rows.append({"condition": c, "seed": seed, "true_cost": final.true_cost, "oracle": ref.get("oracle"),
                     "reverted_steps": sum(any(e.startswith("step-reverted") for e in r.events)
                                           for r in step.records if r.condition == c),
                     "clamped_steps": sum(any(e.startswith("clamped") for e in r.events)
                                          for r in step.records if r.condition == c),
                     "clipped_share": clipped[c], "velocity_process_noise": velocity_noise,
                     **judge(system, env, step.controllers[j], c, DIAGNOSTIC_ROLLOUTS, 10_000 + seed)})
    data = {"configuration": configuration, "seed": seed, "rows": rows, "seconds": time.perf_counter() - t0}
    path.parent.mkdir(parents=True, exist_ok=True)
    write_json(path, data)
    return data


def yardstick_rows(task) -> list[dict]:
    """The noise-aware iLQG judged like the learned controllers, per condition."""
    system, env = system_of(task), system_of(task).make_env()
    return [{"condition": c, **judge(system, env, system.yardstick_controllers(c, 1e-6)["oracle"], c,
                                     DIAGNOSTIC_ROLLOUTS, 10_000)} for c in range(len(task.conditions))]


def write_doc(doc: Path, data: dict) -> Path:
    task = data["task"]
    lines = ["# EM on the Reacher and the torque bounds (SPEC §12)", "",
             f"Generated by `examples/reacher_action_bounds.py` at revision `{data['git_revision']}` on {data['date']}. "
             f"Task `models/reacher.toml`: K = {task['horizon']}, ϖ = {task['noise']['variance']}, "
             f"{len(task['conditions'])} training targets, torques clipped to [−1, 1]; EM from the PD start, "
             f"{data['iterations']} iterations of {data['rollouts']} rollouts per condition, seeds "
             f"{data['seeds']}. *cost*: the loop's true cost-to-go of the final controller against the "
             f"noise-aware iLQG's; the other columns from {DIAGNOSTIC_ROLLOUTS} fresh rollouts of the final "
             "controller: success (the fingertip within 0.02 m of the target at x_(K−1) and ‖u_(K−2)‖ ≤ 0.2), the "
             "misses by cause (a rollout can miss on both), the mean tested torque ‖u_(K−2)‖ and the gain "
             "‖F_(K−2)‖; *clipped*: the share of the last iteration's learning actions the environment clipped; "
             "*Q_vel*: the last fit's process-noise variance on the joint velocities (the median over the steps).", "",
             "| configuration | cost vs iLQG (range) | success (mean, lowest) | share of the misses on the tested torque | "
             "‖F_(K−2)‖ (range) | clipped (mean) | Q_vel (median) | reverted / clamped steps |",
             "|---|---|---|---|---|---|---|---|"]
    for name, seeds in data["results"].items():
        rows = [r for s in seeds for r in s["rows"]]
        gaps = [100 * (r["true_cost"] / r["oracle"] - 1) for r in rows]
        succ = [100 * r["success"] for r in rows]
        missed = sum(1 - r["success"] for r in rows)
        torque = f"{100 * sum(r['torque_misses'] for r in rows) / missed:.0f} %" if missed > 1e-12 else "– (no miss)"
        gains = [r["tested_gain_norm"] for r in rows]
        lines.append(f"| {name} | {min(gaps):+.1f} % to {max(gaps):+.1f} % | {np.mean(succ):.0f} %, {min(succ):.0f} % | "
                     f"{torque} | {min(gains):.2f}–{max(gains):.2f} | {100 * np.mean([r['clipped_share'] for r in rows]):.0f} % | "
                     f"{np.median([r['velocity_process_noise'] for r in rows]):.3g} | "
                     f"{sum(r['reverted_steps'] for r in rows)} / {sum(r['clamped_steps'] for r in rows)} |")
    ys = data["yardstick"]
    lines.append(f"| noise-aware iLQG | – | {100 * np.mean([y['success'] for y in ys]):.0f} %, "
                 f"{100 * min(y['success'] for y in ys):.0f} % | – | "
                 f"{min(y['tested_gain_norm'] for y in ys):.2f}–{max(y['tested_gain_norm'] for y in ys):.2f} | – | – | – |")
    lines += ["", "Per target and seed:", "",
             "| fit | target | seed | cost vs iLQG | success | misses: distance / torque | ‖u_(K−2)‖ | ‖F_(K−2)‖ | "
             "clipped | Q_vel | reverted / clamped steps |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for name, seeds in data["results"].items():
        for r in sorted((r for s in seeds for r in s["rows"]), key=lambda r: (r["condition"], r["seed"])):
            lines.append(f"| {name} | {r['condition']} | {r['seed']} | {100 * (r['true_cost'] / r['oracle'] - 1):+.1f} % | "
                         f"{100 * r['success']:.0f} % | {100 * r['distance_misses']:.0f} % / {100 * r['torque_misses']:.0f} % | "
                         f"{r['tested_action_norm']:.3f} | {r['tested_gain_norm']:.2f} | {100 * r['clipped_share']:.0f} % | "
                         f"{r['velocity_process_noise']:.3g} | {r['reverted_steps']} / {r['clamped_steps']} |")
    for y in data["yardstick"]:
        lines.append(f"| noise-aware iLQG | {y['condition']} | – | – | {100 * y['success']:.0f} % | "
                     f"{100 * y['distance_misses']:.0f} % / {100 * y['torque_misses']:.0f} % | {y['tested_action_norm']:.3f} | "
                     f"{y['tested_gain_norm']:.2f} | – | – | – |")
    lines += ["", "Findings (computed from the results):", ""]
    summary = {name: {"worst_gap": max(100 * (r["true_cost"] / r["oracle"] - 1) for s in seeds for r in s["rows"]),
                      "mean_success": 100 * np.mean([r["success"] for s in seeds for r in s["rows"]]),
                      "lowest_success": 100 * min(r["success"] for s in seeds for r in s["rows"])}
               for name, seeds in data["results"].items()}
    for name, v in summary.items():
        lines.append(f"- **{name}**: {'within' if v['worst_gap'] <= 5 else 'not within'} 5 % of the noise-aware iLQG's "
                     f"cost on every seed and target (worst {v['worst_gap']:+.1f} %); success {v['mean_success']:.0f} % "
                     f"on average, {v['lowest_success']:.0f} % at worst.")
    lines += [f"- The noise-aware iLQG succeeds in at least {100 * min(y['success'] for y in ys):.0f} % of its rollouts on every target.",
              f"- The {sum(len(v) for v in data['results'].values())} EM runs took "
              f"{sum(s['seconds'] for v in data['results'].values() for s in v) / 60:.1f} min in all on this machine.", ""]
    doc.mkdir(parents=True, exist_ok=True)
    path = doc / "reacher_action_bounds.md"
    path.write_text("\n".join(lines))
    return path


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default=str(ROOT / "results" / "reacher_action_bounds"))
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--iterations", type=int, default=10)
    ap.add_argument("--rollouts", type=int, default=10)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--doc", default=None, help="write DIR/reacher_action_bounds.md")
    ap.add_argument("--quick", action="store_true", help="1 seed, 1 condition, K = 20, 1 iteration of 5 rollouts")
    args = ap.parse_args(argv)
    task = load_task(TASK)
    out = Path(args.out)
    if args.quick:
        task = task.replace(conditions=[{"mean": list(task.conditions[0].mean), "target": list(task.conditions[0].target)}],
                            test_conditions=[], horizon=20)
        args.seeds, args.iterations, args.rollouts, args.jobs = 1, 1, 5, 1
    t0 = time.perf_counter()
    jobs = [(task, name, s, args.iterations, args.rollouts, str(out)) for name in CONFIGURATIONS for s in range(args.seeds)]
    if args.jobs > 1:
        with ProcessPoolExecutor(args.jobs) as pool:
            done = list(pool.map(run_seed, *zip(*jobs)))
    else:
        done = [run_seed(*j) for j in jobs]
    results = {name: [d for d in done if d["configuration"] == name] for name in CONFIGURATIONS}
    data = {"task": json.loads(task.to_json()), "iterations": args.iterations, "rollouts": args.rollouts,
            "seeds": list(range(args.seeds)), "results": results, "yardstick": yardstick_rows(task),
            "git_revision": git_revision(), "date": datetime.date.today().isoformat(),
            "seconds": time.perf_counter() - t0}
    write_json(out / "results.json", data)
    if args.doc:
        print(f"written {write_doc(Path(args.doc), data)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
