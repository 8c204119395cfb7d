"""One cell of the study: one variant on one training seed, trained and then evaluated on the test set.

A cell's folder holds the run (resumable: :func:`~emgps_casadi.gps.run_gps` /
:func:`~emgps_casadi.gps.run_emgps`) and, once finished, ``evaluation.json`` (written atomically,
last) and ``test_rollouts.npz``; a cell whose ``evaluation.json`` exists is not run again.
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

import numpy as np

from ..config import Task
from ..controllers import load_controllers
from ..em import EMSettings
from ..evaluation import evaluate_policy
from ..evaluation.protocol import TestSet, training_test_set
from ..files import write_json
from ..learning_loop.run_folder import finished_run
from ..gps import EMGPS_ALGORITHMS, EMGPSSettings, GPSSettings, run_emgps, run_gps
from ..policy import GaussianMLPPolicy, for_condition, theorem1_bound
from ..tasks import system_of
from .config import StudyConfig
from .variants import variant


def cell_folder(out: Path, name: str, seed: int) -> Path:
    return Path(out) / "runs" / variant(name).folder / f"seed{seed}"


def _learning_curve_baseline(history: dict) -> list[dict]:
    """Per iteration ≥ 1: the global policy's mean success and cost over the conditions, and the rollouts used so far."""
    per_it = {}
    rollouts = GPSSettings.from_dict(history["settings"]).resolved("rollouts_per_condition")
    for r in history["records"]:
        if r["policy"]:
            per_it.setdefault(r["iteration"], []).append(r["policy"])
    n_cond = len(history["conditions"])
    return [{"iteration": i, "learning_samples": i * n_cond * rollouts,
             "success_rate": float(np.mean([p["success_rate"] for p in ps])),
             "true_cost": float(np.mean([p["true_cost"] for p in ps]))} for i, ps in sorted(per_it.items())]


def run_cell(task: Task, name: str, seed: int, config: StudyConfig, out: Path) -> dict:
    """Train and evaluate one cell (see the module docstring); return its ``evaluation.json`` content."""
    v = variant(name)
    folder = cell_folder(out, name, seed)
    done = folder / "evaluation.json"
    if done.exists():
        return json.loads(done.read_text())
    folder.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    extra = {}
    if not v.is_emgps:
        rollouts = {} if config.baseline_rollouts is None else {"rollouts_per_condition": config.baseline_rollouts}
        settings = GPSSettings(algorithm=v.algorithm, identification=v.identification, seed=seed,
                               evaluation_rollouts=config.evaluation_rollouts, **rollouts)
        res = run_gps(task, settings, iterations=config.baseline_iterations, out_dir=folder)
        curve = _learning_curve_baseline(finished_run(folder, name))
        rollouts_used = curve[-1]["learning_samples"]
    else:
        source = cell_folder(out, v.start_from, seed)
        base_hist = finished_run(source, name, needs=("controllers.npz",), algorithm=EMGPS_ALGORITHMS[v.algorithm],
                                 what="baseline run")
        controllers0 = load_controllers(source / "controllers.npz")
        em = EMSettings.for_task(task, paper=v.step_rule == "paper", rollouts_per_condition=config.em_rollouts,
                                 evaluation_rollouts=config.evaluation_rollouts,
                                 tested_action_weight=config.tested_action_weight if v.penalises_tested_action else 0.0)
        policy = dataclasses.replace(EMGPSSettings().policy, step_input=v.step_input)
        settings = EMGPSSettings(em=em, policy=policy, evaluation_rollouts=config.evaluation_rollouts, seed=seed)
        res = run_emgps(task, controllers0, settings, iterations=config.em_iterations, out_dir=folder)
        base_curve = _learning_curve_baseline(base_hist)
        base_used = base_curve[-1]["learning_samples"]
        n_cond = len(task.conditions)
        curve = []
        for i in range(1, config.em_iterations + 1):
            ps = [p for p in res.policy_records if p["iteration"] == i]
            curve.append({"iteration": i, "learning_samples": base_used + i * n_cond * config.em_rollouts,
                          "success_rate": float(np.mean([p["success_rate"] for p in ps])),
                          "true_cost": float(np.mean([p["true_cost"] for p in ps]))})
        rollouts_used = curve[-1]["learning_samples"]
        # the log-likelihood per condition and iteration (the last inner EM iteration's, before and after)
        extra["loglik"] = {str(c): [[it["loglik"], it["loglik_new"]] for r in res.em_records if r.condition == c
                                    for it in r.em[-1:]] for c in range(n_cond)}
        S0 = np.stack([c.cov for c in controllers0])
        SI = np.stack([c.cov for c in res.controllers])
        thm = theorem1_bound(res.policy.cov, S0, SI)
        extra["theorem1"] = {"lhs": thm.lhs, "rhs": thm.rhs, "middle": thm.middle, "holds": bool(thm.lhs >= thm.rhs),
                             "trace_decreased": thm.trace_decreased}
    seconds = time.perf_counter() - t0
    # the evaluation protocol (SPEC §10): the global policy, and the local controllers of its
    # training starts on the same test experiments (each test start uses its source condition's)
    test_set = TestSet.from_dict(json.loads((Path(out) / "test_set.json").read_text()))
    policy = GaussianMLPPolicy.load(folder / "policy.pt")
    # the policy sees each test distribution's input, its target where the task has targets (SPEC §12)
    seen = system_of(test_set.task(task))
    ev = evaluate_policy(task, [for_condition(policy, seen.policy_input(j)) for j in range(test_set.n_dists)], test_set,
                         config.n_rollouts, seed=config.test_seed)
    # a local controller is made for one training condition: on held-out targets it is judged on those
    local_set = training_test_set(task) if test_set.held_out else test_set
    local = evaluate_policy(task, [res.controllers[c] for c in local_set.source], local_set, config.n_rollouts,
                            seed=config.test_seed)
    ev.trajectories.save(folder / "test_rollouts.npz")
    # the local controllers' feedback at the step whose action the task's success test reads: what
    # decides the test's action check near the optimum (docs/success_ridge.md)
    tested = system_of(task).tested_action()
    if tested is not None:
        extra["tested_gain"] = {str(c): ctl.F[tested.step].tolist() for c, ctl in enumerate(res.controllers)}
    result = {"variant": name, "seed": seed, "policy": ev.to_dict(), "local": local.summary(),
              "learning_curve": curve, "learning_samples": rollouts_used, "train_seconds": seconds, **extra}
    write_json(done, result)
    return result
