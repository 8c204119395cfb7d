"""The real EM loop on a system: sample, refit the dynamics, run EM, evaluate (SPEC §5–7, §10).

Each iteration, for every condition: ``S`` rollouts under the current controller (its covariance
raised to the dynamics settings' ``exploration_variance``), a refit of
the dynamics with the true states latent (SPEC §2.5), ``inner_iterations`` EM iterations on
that model, and an evaluation of the controller on fresh rollouts of the true system (true
cost-to-go, the paper's success test, the distance at the tested state), beside the
exact-model optimum and the noise-blind LQR (SPEC §10). With ``out_dir`` every iteration is
written atomically (the controllers of every iteration too) and an interrupted run resumes
from the last completed iteration.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np

from ..controllers import LinearGaussianController, load_controllers, save_controllers, with_exploration
from ..dynamics import DynamicsFitter, DynamicsSettings, cost_channel_values
from ..files import write_json
from ..metrics import SuccessTest, summarize
from ..rollouts import Trajectories, sample_rollouts
from ..trajopt.reference import exact_model_optimum, noise_blind_lqr


@dataclass
class LoopRecord:
    """One condition at one iteration of the real loop."""

    iteration: int
    condition: int
    true_cost: float
    """Mean true cost-to-go ``Σ_k Y_k`` of the controller *entering* this iteration, over fresh rollouts."""
    true_cost_se: float
    """Standard error of ``true_cost``."""
    final_distance: float
    """Mean true distance ``|p_K - p*|`` at the state of the success test (SPEC §10)."""
    trace_sum: float
    """``Σ_k tr Σ_k`` of that controller."""
    success_rate: float = float("nan")
    """Fraction of the fresh rollouts that pass the paper's success test."""
    em: list = field(default_factory=list)
    """The EM iterations' records (dicts) run on this iteration's model."""
    fit_report: dict | None = None
    """What the dynamics fit did (method used, convergence, fallbacks), when the fitter reports it."""
    reference: dict | None = None
    """Expected costs of the exact-model optimum and the noise-blind LQR from this condition."""
    seconds: dict = field(default_factory=dict)
    """Wall time of sampling, fitting, E-step, M-step and covariance update (graph builds included)."""


def evaluate_controller(env, controller, condition: int, n: int, seed) -> dict:
    """Return the true cost-to-go (mean, s.e.), success rate and distance of ``controller`` on ``n`` fresh rollouts."""
    traj = sample_rollouts(env, controller, [condition], n, seed=seed)
    m = summarize(traj, SuccessTest.for_task(env.unwrapped.task))
    return {k: m[k] for k in ("true_cost", "true_cost_se", "final_distance", "success_rate")}


def reference_costs(task, conditions) -> dict[int, dict] | None:
    """Return per condition the expected costs of the exact-model optimum and the noise-blind LQR (SPEC §10).

    ``None`` when the task is not the linear point mass (walls or a speed cap make it nonlinear).
    """
    if task.physics.walls or task.physics.speed_cap is not None:
        return None
    return {c: {"oracle": exact_model_optimum(task, c).expected_cost, "lqr": noise_blind_lqr(task, c).expected_cost}
            for c in conditions}


def run_em_loop(
    optimizer,
    env,
    controller0,
    iterations: int,
    dynamics_settings: DynamicsSettings | None = None,
    conditions: Sequence[int] | None = None,
    out_dir=None,
    progress: bool = False,
):
    """Return ``(controllers, records)`` of the real EM loop (see the module docstring).

    Parameters
    ----------
    optimizer : EMTrajectoryOptimizer
    env : PointMass (the true, noisily measured system)
    controller0 : LinearGaussianController, or one per condition
    iterations : number of sample–fit–EM iterations (paper: I = 9)
    dynamics_settings : settings of the dynamics fit (default: noise-aware, for the env's task)
    conditions : condition indices (default: all of the task's)
    out_dir : folder for ``history.json``, ``controllers.npz`` and the rollouts, written after
        every iteration; a run finding them there resumes after the last completed iteration
    progress : show a progress bar

    Returns
    -------
    controllers : list of LinearGaussianController, one per condition, after the last iteration
    records : list of LoopRecord; ``iterations + 1`` per condition (the last one evaluates the
        final controller and has no EM records)
    """
    s = optimizer.settings
    task = env.unwrapped.task
    conditions = list(range(len(task.conditions))) if conditions is None else list(conditions)
    dyn = DynamicsSettings.for_task(task) if dynamics_settings is None else dynamics_settings
    if dyn.cost_channel != optimizer.cost_channel:
        raise ValueError(
            f"the optimizer's cost_channel {optimizer.cost_channel!r} differs from the dynamics fit's {dyn.cost_channel!r}"
        )
    if isinstance(controller0, LinearGaussianController):
        controllers = [controller0] * len(conditions)
    else:
        controllers = list(controller0)
        if len(controllers) != len(conditions):
            raise ValueError(f"controller0 has {len(controllers)} controllers for {len(conditions)} conditions")
    fitters = [DynamicsFitter(dyn) for _ in conditions]
    records: list[LoopRecord] = []
    start = 0
    out = None if out_dir is None else Path(out_dir)
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        if (out / "history.json").exists() and (out / "controllers.npz").exists():
            saved = json.loads((out / "history.json").read_text())
            start = saved["completed_iterations"]
            # the final evaluation of a shorter run is redone as part of the next iteration
            records = [LoopRecord(**r) for r in saved["records"] if r["iteration"] < start]
            controllers = load_controllers(out / "controllers.npz")
            # rebuild the dynamics buffers from the saved rollouts (the GMM prior is refitted)
            for j, c in enumerate(conditions):
                for i in range(max(0, start - dyn.buffer_length), start):
                    fitters[j].fit(Trajectories.load(out / f"rollouts_it{i:02d}_c{c}.npz"))
    if out is not None and start == 0:
        save_controllers(out / "controllers_it00.npz", controllers)
    root = np.random.SeedSequence(s.seed)
    seeds = root.generate_state(4 * (iterations + 1) * len(conditions)).reshape(iterations + 1, len(conditions), 4)

    refs = reference_costs(task, conditions) or {}

    def final_records(i):
        for j, c in enumerate(conditions):
            ev = evaluate_controller(env, controllers[j], c, s.evaluation_rollouts, int(seeds[i, j, 0]))
            records.append(LoopRecord(i, c, trace_sum=float(np.sum(controllers[j].chol ** 2)), reference=refs.get(c), **ev))

    steps = range(start, iterations)
    if progress:
        from tqdm.auto import tqdm

        steps = tqdm(steps, desc=f"EM ({s.mode})", initial=start, total=iterations)
    for i in steps:
        for j, c in enumerate(conditions):
            ctl = controllers[j]
            ev = evaluate_controller(env, ctl, c, s.evaluation_rollouts, int(seeds[i, j, 0]))
            # the fit's rollouts explore at least at the exploration variance (SPEC §2.5: it helps the
            # identification more than more rollouts); the evaluation above uses the controller as is
            explorer = with_exploration(ctl, dyn.exploration_variance) if dyn.exploration_variance else ctl
            t0 = time.perf_counter()
            traj = sample_rollouts(env, explorer, [c], s.rollouts_per_condition, seed=int(seeds[i, j, 1]))
            t_sample = time.perf_counter() - t0
            t0 = time.perf_counter()
            fitted = fitters[j].fit(traj)
            model = fitted.model_
            t_fit = time.perf_counter() - t0
            report = getattr(fitted, "report_", None)
            y = cost_channel_values(traj.costs, dyn.cost_channel, dyn.cost_scale)[:, :, None]
            # the data mode conditions on the rollouts' costs, so its θ^i is the controller that
            # produced them (the explorer), not the one it was derived from
            start_ctl = explorer if s.mode == "data" else ctl
            new, hist = optimizer.fit(
                model, start_ctl, y=y, iterations=s.inner_iterations, rng=np.random.default_rng(int(seeds[i, j, 2]))
            )
            controllers[j] = new
            em_dicts = hist.to_dicts()
            seconds = {"sampling": t_sample, "fit": t_fit}
            for key in ("build", "estep", "mstep", "covariance"):
                seconds[key] = float(sum(it["seconds"][key] for it in em_dicts))
            records.append(
                LoopRecord(
                    i, c, trace_sum=float(np.sum(ctl.chol**2)), em=em_dicts, fit_report=report,
                    reference=refs.get(c), seconds=seconds, **ev,
                )
            )
            if out is not None:
                traj.save(out / f"rollouts_it{i:02d}_c{c}.npz")
        if out is not None:
            save_controllers(out / f"controllers_it{i + 1:02d}.npz", controllers)
            save_controllers(out / "controllers.npz", controllers)
            write_json(out / "history.json", {"completed_iterations": i + 1, "records": [r.__dict__ for r in records]})
    if not any(r.iteration == iterations for r in records):
        final_records(iterations)
        if out is not None:
            write_json(out / "history.json", {"completed_iterations": iterations, "records": [r.__dict__ for r in records]})
    return controllers, records
