"""The real EM loop on a system: sample, refit the dynamics, run EM, evaluate (SPEC §5–7, §10).

Each iteration, for every condition: ``S`` rollouts under the current controller (its covariance
raised to the dynamics settings' ``exploration_variance``), a refit of
the dynamics with the true states latent (SPEC §2.5), ``inner_iterations`` EM iterations on
that model, and an evaluation of the controller on fresh rollouts of the true system (true
cost-to-go, the paper's success test, the distance at the tested state), beside the
exact-model optimum and the noise-blind LQR (SPEC §10). With ``out_dir`` every iteration is
written atomically (the controllers of every iteration too) and an interrupted run resumes
from the last completed iteration. ``history.json`` also holds the run's configuration (the EM
and dynamics settings, the task, the conditions and a digest of the initial controllers): a
folder that holds a run with another configuration, or more iterations than asked for, is
refused with a :class:`~emgps_casadi.config.UsageError` naming the first setting that differs.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np

from ..config import UsageError, to_dict
from ..controllers import LinearGaussianController, load_controllers, save_controllers, with_exploration
from ..dynamics import DynamicsFitter, DynamicsSettings, cost_channel_values
from .. import run_folder
from ..files import package_versions, write_json
from ..metrics import summarize
from ..tasks import system_of
from ..rollouts import drop_nonfinite, sample_rollouts

log = logging.getLogger(__name__)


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
    events: list = field(default_factory=list)
    """What the loop itself had to do this iteration (rollouts dropped, a step reverted), one line each."""
    step_fraction: float = 1.0
    """The fraction of the EM step taken from this iteration's controller (``revert_on_rise``)."""


EVALUATION_KEYS = ("true_cost", "true_cost_se", "final_distance", "success_rate")


def evaluate_controller(env, controller, condition: int, n: int, seed) -> dict:
    """Return the true cost-to-go (mean, s.e.), success rate and distance of ``controller`` on ``n`` fresh rollouts."""
    traj = sample_rollouts(env, controller, [condition], n, seed=seed)
    m = summarize(traj, system_of(env.unwrapped.task).success_test())
    return {k: m[k] for k in EVALUATION_KEYS}


def reference_costs(task, conditions) -> dict[int, dict] | None:
    """Return per condition the yardsticks' expected costs (SPEC §10, §12): :meth:`System.reference_costs`.

    The point mass: the exact-model optimum and the noise-blind LQR; the Reacher: noise-aware
    iLQG and noise-blind iLQR by Monte Carlo. ``None`` when the task's system has none.
    """
    system = system_of(task)
    refs = {c: system.reference_costs(c) for c in conditions}
    return None if all(r is None for r in refs.values()) else refs


CONFIG_KEYS = ("settings", "task", "dynamics", "conditions", "initial_controllers")
"""The configuration ``history.json`` stores and a resumed run must match, in the order compared."""


def controllers_digest(controllers: Sequence[LinearGaussianController]) -> str:
    """Return a short SHA-256 digest of the controllers' ``F``, ``e`` and ``chol`` (one per condition)."""
    h = hashlib.sha256()
    for ctl in controllers:
        for arr in (ctl.F, ctl.e, ctl.chol):
            h.update(np.ascontiguousarray(arr, dtype=np.float64).tobytes())
    return h.hexdigest()[:16]


def _plain(value):
    # NumPy scalars and arrays that settings accept, as JSON data
    if isinstance(value, (np.generic, np.ndarray)):
        return value.tolist()
    raise TypeError(f"{type(value).__name__} is not JSON data")


_RECORD_FIELDS = {f.name for f in dataclasses.fields(LoopRecord)}
_RECORD_REQUIRED = {f.name for f in dataclasses.fields(LoopRecord)
                    if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING}


def run_em_loop(
    optimizer,
    env,
    controller0,
    iterations: int,
    dynamics_settings: DynamicsSettings | None = None,
    conditions: Sequence[int] | None = None,
    out_dir=None,
    progress: bool = False,
    on_iteration=None,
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
        every iteration; a run finding them there resumes after the last completed iteration,
        provided the folder's configuration is this one and it holds at most ``iterations``
    progress : show a progress bar
    on_iteration : called as ``on_iteration(i, controllers, rollouts)`` after every iteration ``i`` this
        call runs, with the controllers it made and ``{condition: Trajectories}`` it fitted them on
        (EM-GPS's guided step takes its pairs from here, SPEC §9)

    Returns
    -------
    controllers : list of LinearGaussianController, one per condition, after the last iteration
    records : list of LoopRecord; ``iterations + 1`` per condition (the last one evaluates the
        final controller and has no EM records)

    Raises
    ------
    UsageError
        An impossible argument (its name first), or an ``out_dir`` that cannot be resumed: another
        configuration, more completed iterations than asked for, a damaged ``history.json``.
    FloatingPointError
        A controller produced a non-finite action (it diverged); the message says at which
        iteration, and the completed iterations stay in ``out_dir``.
    RuntimeError
        A CasADi/IPOPT failure, prefixed with the iteration and condition.
    """
    s = optimizer.settings
    task = env.unwrapped.task
    if isinstance(iterations, bool) or not isinstance(iterations, (int, np.integer)) or iterations < 1:
        raise UsageError(f"iterations: must be an integer of at least 1, got {iterations!r}")
    iterations = int(iterations)
    conditions = run_folder.check_conditions(conditions, len(task.conditions))
    dyn = DynamicsSettings.for_task(task) if dynamics_settings is None else dynamics_settings
    if dyn.cost_channel != optimizer.cost_channel:
        raise UsageError(
            f"cost_channel: the optimizer's {optimizer.cost_channel!r} differs from the dynamics fit's {dyn.cost_channel!r}"
        )
    if isinstance(controller0, LinearGaussianController):
        controllers = [controller0] * len(conditions)
    else:
        controllers = list(controller0)
        if len(controllers) != len(conditions):
            raise UsageError(f"controller0 has {len(controllers)} controllers for {len(conditions)} conditions")
    for ctl in controllers:
        if (ctl.K, ctl.nx, ctl.nu) != (task.horizon, task.nx, task.nu):
            raise UsageError(f"controller0: (K, nx, nu) = {(ctl.K, ctl.nx, ctl.nu)} does not match the task's "
                             f"{(task.horizon, task.nx, task.nu)}")
    # compared like with like: as history.json holds it
    config = json.loads(json.dumps({
        "settings": s.to_dict(), "task": to_dict(task), "dynamics": dyn.to_dict(), "conditions": conditions,
        "initial_controllers": controllers_digest(controllers),
    }, default=_plain))
    system = system_of(task)
    costs = {c: system.cost(c) for c in conditions}
    fitters = [DynamicsFitter(dyn) for _ in conditions]
    # revert_on_rise: per condition the controller the last step started from with its evaluation, and
    # the fraction of the EM step the next one takes
    kept: list = [None] * len(conditions)
    fraction = [1.0] * len(conditions)
    records: list[LoopRecord] = []
    start = 0
    out = None if out_dir is None else Path(out_dir)
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        saved, start = run_folder.resume(out, config, iterations, required=CONFIG_KEYS, record_fields=_RECORD_FIELDS,
                                         record_required=_RECORD_REQUIRED)
        if saved is not None:
            needed = [out / "controllers.npz"] + run_folder.buffered_rollout_files(out, conditions, start,
                                                                                     dyn.buffer_length)
            if s.revert_on_rise and start > 0:
                needed.append(out / "kept_controllers.npz")
            run_folder.check_files(needed, start)
            # the final evaluation of a shorter run is redone as part of the next iteration
            records = [LoopRecord(**r) for r in saved["records"] if r["iteration"] < start]
            controllers = load_controllers(out / "controllers.npz")
            if s.revert_on_rise and start > 0:
                kept_ctls = load_controllers(out / "kept_controllers.npz")
                last = {r.condition: r for r in records if r.iteration == start - 1}
                for j, c in enumerate(conditions):
                    kept[j] = (kept_ctls[j], {k: getattr(last[c], k) for k in EVALUATION_KEYS})
                    fraction[j] = last[c].step_fraction
            run_folder.refill_buffers(fitters, out, conditions, start, dyn.buffer_length)
    if out is not None and start == 0:
        save_controllers(out / "controllers_it00.npz", controllers)

    def history(completed):
        return {**config, "versions": package_versions(), "iterations": iterations, "completed_iterations": completed,
                "records": [r.__dict__ for r in records]}

    def failed(err, i, c=None):
        # where it happened, and what is kept; the original error stays chained for its traceback.
        # A solver's message may run over lines, so it comes last; a diverged action's is one line.
        kept = f"; {out} holds the {i} completed iterations" if out is not None and i > 0 else ""
        if c is None:
            return type(err)(f"{err} at iteration {i}{kept}")
        return type(err)(f"at iteration {i}, condition {c}{kept}: {err}")

    seeds = run_folder.iteration_seeds(s.seed, iterations, len(conditions))

    refs = reference_costs(task, conditions) or {}

    def eval_seed(i, j):
        # a guarded run compares evaluations across iterations: on common random numbers (the same
        # starts and measurement noise every iteration) a rise is the controller's, not the draw's
        return int(seeds[0 if s.revert_on_rise else i, j, 0])

    def guarded(j, ctl, ev, events):
        # revert_on_rise: the controller to step from and its evaluation
        if not s.revert_on_rise or kept[j] is None:
            return ctl, ev
        prev_ctl, prev_ev = kept[j]
        margin = 2.0 * float(np.hypot(ev["true_cost_se"], prev_ev["true_cost_se"]))
        if ev["true_cost"] > prev_ev["true_cost"] + margin:
            fraction[j] /= 2.0
            events.append(f"step-reverted: the true cost rose from {prev_ev['true_cost']:.6g} to {ev['true_cost']:.6g} "
                          f"(by more than {margin:.3g}, two standard errors); back to the controller before the step, "
                          f"the next step {fraction[j]:g} of EM's")
            return prev_ctl, prev_ev
        fraction[j] = min(1.0, 2.0 * fraction[j])
        return ctl, ev

    def final_records(i):
        for j, c in enumerate(conditions):
            try:
                ev = evaluate_controller(env, controllers[j], c, s.evaluation_rollouts, eval_seed(i, j))
            except FloatingPointError as err:
                raise failed(err, i) from err
            events: list[str] = []
            controllers[j], ev = guarded(j, controllers[j], ev, events)
            records.append(LoopRecord(i, c, trace_sum=float(np.sum(controllers[j].chol ** 2)), reference=refs.get(c),
                                      events=events, step_fraction=fraction[j], **ev))

    steps = run_folder.iterations_to_run(start, iterations, progress, f"EM ({s.mode})")
    for i in steps:
        fitted_on = {}
        for j, c in enumerate(conditions):
            try:
                events = []
                ctl = controllers[j]
                ev = evaluate_controller(env, ctl, c, s.evaluation_rollouts, eval_seed(i, j))
                ctl, ev = guarded(j, ctl, ev, events)
                kept[j] = (ctl, ev)
                # the fit's rollouts explore at least at the exploration variance (SPEC §2.5: it helps the
                # identification more than more rollouts); the evaluation above uses the controller as is
                explorer = with_exploration(ctl, dyn.exploration_variance) if dyn.exploration_variance else ctl
                t0 = time.perf_counter()
                traj = sample_rollouts(env, explorer, [c], s.rollouts_per_condition, seed=int(seeds[i, j, 1]))
                t_sample = time.perf_counter() - t0
                traj, dropped = drop_nonfinite(traj)
                if dropped:
                    events.append(dropped)
                    log.warning("%s", dropped)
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
                    model, start_ctl, y=y, iterations=s.inner_iterations, rng=np.random.default_rng(int(seeds[i, j, 2])),
                    cost=costs[c],
                )
                if fraction[j] < 1.0:
                    # half steps after a reverted one: F and e part of the way, Σ the EM solution's
                    f = fraction[j]
                    new = new.with_params(F=ctl.F + f * (new.F - ctl.F), e=ctl.e + f * (new.e - ctl.e))
                controllers[j] = new
                em_dicts = hist.to_dicts()
                seconds = {"sampling": t_sample, "fit": t_fit}
                for key in ("build", "estep", "mstep", "covariance"):
                    seconds[key] = float(sum(it["seconds"][key] for it in em_dicts))
                records.append(
                    LoopRecord(
                        i, c, trace_sum=float(np.sum(ctl.chol**2)), em=em_dicts, fit_report=report,
                        reference=refs.get(c), seconds=seconds, events=events, step_fraction=fraction[j], **ev,
                    )
                )
                fitted_on[c] = traj
                if out is not None:
                    traj.save(run_folder.rollout_file(out, i, c))
            except FloatingPointError as err:  # its message names the condition
                raise failed(err, i) from err
            except RuntimeError as err:
                if type(err) is not RuntimeError:
                    raise
                raise failed(err, i, c) from err
        if out is not None:
            if s.revert_on_rise:
                save_controllers(out / "kept_controllers.npz", [k[0] for k in kept])
            save_controllers(out / f"controllers_it{i + 1:02d}.npz", controllers)
            save_controllers(out / "controllers.npz", controllers)
            write_json(out / "history.json", history(i + 1))
        if on_iteration is not None:
            on_iteration(i, list(controllers), fitted_on)
    if not any(r.iteration == iterations for r in records):
        final_records(iterations)
        if out is not None:
            write_json(out / "history.json", history(iterations))
    return controllers, records
