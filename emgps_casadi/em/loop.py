"""The real EM loop on a system: sample, refit the dynamics, run EM, evaluate (SPEC §5–7, §10).

Each iteration, for every condition: ``S`` rollouts under the current controller (its covariance
raised to the dynamics settings' ``exploration_variance``), a refit of
the dynamics with the true states latent (SPEC §2.5), ``inner_iterations`` EM iterations on
that model, and an evaluation of the controller on fresh rollouts of the true system (true
cost-to-go, final distance). With ``out_dir`` every iteration is written atomically and an
interrupted run resumes from the last completed iteration.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np

from ..controllers import LinearGaussianController
from ..dynamics import DynamicsFitter, DynamicsSettings, cost_channel_values, with_exploration
from ..rollouts import Trajectories, sample_rollouts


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
    """Mean true final distance ``|p_{K+1} - p*|``."""
    trace_sum: float
    """``Σ_k tr Σ_k`` of that controller."""
    em: list = field(default_factory=list)
    """The EM iterations' records (dicts) run on this iteration's model."""
    fit_seconds: float = 0.0
    em_seconds: float = 0.0


def evaluate_controller(env, controller, condition: int, n: int, seed) -> dict:
    """Return the true cost-to-go (mean, s.e.) and final distance of ``controller`` on ``n`` fresh rollouts."""
    traj = sample_rollouts(env, controller, [condition], n, seed=seed)
    ctg = traj.cost_to_go()
    target = np.asarray(env.unwrapped.cost.x_target[:2])
    dist = np.linalg.norm(traj.states[:, -1, :2] - target, axis=1)
    return {
        "true_cost": float(ctg.mean()),
        "true_cost_se": float(ctg.std(ddof=1) / np.sqrt(n)) if n > 1 else 0.0,
        "final_distance": float(dist.mean()),
    }


def _write_json(path: Path, data) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(data, indent=1))
    tmp.replace(path)


def _save_controllers(path: Path, controllers: Sequence[LinearGaussianController]) -> None:
    tmp = path.with_name(path.name + ".tmp.npz")
    arrays = {}
    for c, ctl in enumerate(controllers):
        arrays[f"F{c}"], arrays[f"e{c}"], arrays[f"chol{c}"] = ctl.F, ctl.e, ctl.chol
    np.savez(tmp, **arrays)
    tmp.replace(path)


def load_controllers(path) -> list[LinearGaussianController]:
    """Load the controllers written by :func:`run_em_loop` (``controllers.npz``)."""
    with np.load(path) as data:
        n = sum(1 for k in data.files if k.startswith("F"))
        return [LinearGaussianController(F=data[f"F{c}"], e=data[f"e{c}"], chol=data[f"chol{c}"]) for c in range(n)]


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
    root = np.random.SeedSequence(s.seed)
    seeds = root.generate_state(4 * (iterations + 1) * len(conditions)).reshape(iterations + 1, len(conditions), 4)

    def final_records(i):
        for j, c in enumerate(conditions):
            ev = evaluate_controller(env, controllers[j], c, s.evaluation_rollouts, int(seeds[i, j, 0]))
            records.append(LoopRecord(i, c, trace_sum=float(np.sum(controllers[j].chol ** 2)), **ev))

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
            traj = sample_rollouts(env, explorer, [c], s.rollouts_per_condition, seed=int(seeds[i, j, 1]))
            t0 = time.perf_counter()
            model = fitters[j].fit(traj).model_
            t_fit = time.perf_counter() - t0
            y = cost_channel_values(traj.costs, dyn.cost_channel, dyn.cost_scale)[:, :, None]
            t0 = time.perf_counter()
            new, hist = optimizer.fit(
                model, ctl, y=y, iterations=s.inner_iterations, rng=np.random.default_rng(int(seeds[i, j, 2]))
            )
            controllers[j] = new
            records.append(
                LoopRecord(
                    i, c, trace_sum=float(np.sum(ctl.chol**2)), em=hist.to_dicts(), fit_seconds=t_fit,
                    em_seconds=time.perf_counter() - t0, **ev,
                )
            )
            if out is not None:
                traj.save(out / f"rollouts_it{i:02d}_c{c}.npz")
        if out is not None:
            _save_controllers(out / "controllers.npz", controllers)
            _write_json(out / "history.json", {"completed_iterations": i + 1, "records": [r.__dict__ for r in records]})
    if not any(r.iteration == iterations for r in records):
        final_records(iterations)
        if out is not None:
            _write_json(out / "history.json", {"completed_iterations": iterations, "records": [r.__dict__ for r in records]})
    return controllers, records
