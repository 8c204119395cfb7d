"""The real EM loop on a system: sample, refit the dynamics, run EM, evaluate (SPEC §5–7, §10).

Each iteration, for every condition: ``S`` rollouts under the current controller (its covariance
raised to the dynamics settings' ``exploration_variance``), a refit of
the dynamics with the true states latent (SPEC §2.5), ``inner_iterations`` EM iterations on
that model, and an evaluation of the controller on fresh rollouts of the true system (true
cost-to-go, the paper's success test, the distance at the tested state), beside the
exact-model optimum and the noise-blind LQR (SPEC §10). This is EM's :class:`EMStep` in the
skeleton every learning loop shares (:mod:`emgps_casadi.learning_loop`), which owns the resume,
the seeds, the buffers and the files. With ``out_dir`` every iteration is
written atomically (the controllers of every iteration too) and an interrupted run resumes
from the last completed iteration. ``history.json`` also holds the run's configuration (the EM
and dynamics settings, the task, the conditions and a digest of the initial controllers): a
folder that holds a run with another configuration, or more iterations than asked for, is
refused with a :class:`~emgps_casadi.config.UsageError` naming the first setting that differs.
"""

from __future__ import annotations

import hashlib
import logging
import time
from dataclasses import dataclass, field
from typing import Sequence

import gymnasium as gym
import numpy as np

from ..config import UsageError, to_dict
from ..controllers import LinearGaussianController, load_controllers, save_controllers, with_exploration
from ..dynamics import DynamicsFitter, DynamicsSettings, cost_channel_values
from .action_box import clamp_to_action_bounds
from ..learning_loop import (EVALUATION_KEYS, as_saved, check_iterations, evaluate_controller, in_condition,
                             reference_costs, run_loop)
from ..learning_loop import run_folder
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
    success_probability: float | None = None
    """The exact probability of passing the success test, where the system has an exact linear model."""


CONFIG_KEYS = ("settings", "task", "dynamics", "conditions", "initial_controllers")
"""The configuration ``history.json`` stores and a resumed run must match, in the order compared."""


def controllers_digest(controllers: Sequence[LinearGaussianController]) -> str:
    """Return a short SHA-256 digest of the controllers' ``F``, ``e`` and ``chol`` (one per condition)."""
    h = hashlib.sha256()
    for ctl in controllers:
        for arr in (ctl.F, ctl.e, ctl.chol):
            h.update(np.ascontiguousarray(arr, dtype=np.float64).tobytes())
    return h.hexdigest()[:16]


class EMStep:
    """EM's step in the learning-loop skeleton (:func:`~emgps_casadi.learning_loop.run_loop`).

    Each iteration and condition: evaluate the controller entering it (with ``revert_on_rise``, go
    back to the one before when its true cost rose), sample the explorer, refit the dynamics, run
    ``inner_iterations`` EM iterations on that model. After the last iteration the final
    controllers are evaluated (the record of iteration ``iterations``, without EM records).
    """

    record_type = LoopRecord

    def __init__(self, optimizer, env, controller0, dynamics_settings=None, conditions=None):
        s = self.settings = optimizer.settings
        self.optimizer, self.env = optimizer, env
        task = env.unwrapped.task
        self.conditions = conditions = run_folder.check_conditions(conditions, len(task.conditions))
        dyn = self.dynamics = DynamicsSettings.for_task(task) if dynamics_settings is None else dynamics_settings
        if dyn.cost_channel != optimizer.cost_channel:
            raise UsageError(f"cost_channel: the optimizer's {optimizer.cost_channel!r} differs from the dynamics "
                             f"fit's {dyn.cost_channel!r}")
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
        self.controllers = controllers
        self.config = as_saved({
            "settings": s.to_dict(), "task": to_dict(task), "dynamics": dyn.to_dict(), "conditions": conditions,
            "initial_controllers": controllers_digest(controllers),
        })
        system = system_of(task)
        self.costs = {c: system.cost(c) for c in conditions}
        self.fitters = [DynamicsFitter(dyn) for _ in conditions]
        self.buffer_length = dyn.buffer_length
        self.description = f"EM ({s.mode})"
        # revert_on_rise: per condition the controller the last step started from with its evaluation,
        # and the fraction of the EM step the next one takes
        self.kept: list = [None] * len(conditions)
        self.fraction = [1.0] * len(conditions)
        self.records: list[LoopRecord] = []
        self.refs = reference_costs(task, conditions) or {}
        if s.clamp_to_action_bounds:
            space = getattr(env, "action_space", None)
            if not isinstance(space, gym.spaces.Box):
                raise UsageError(f"clamp_to_action_bounds: the environment's action space must be a Box, got {space!r}")
            self.action_bounds = (np.asarray(space.low, float).reshape(-1), np.asarray(space.high, float).reshape(-1))

    # --- the folder --------------------------------------------------------------------------
    def resume_files(self, out, start):
        return [out / "controllers.npz"] + ([out / "kept_controllers.npz"] if self.settings.revert_on_rise
                                            and start > 0 else [])

    def restore(self, out, saved, start):
        # the final evaluation of a shorter run is redone as part of the next iteration
        self.records = [LoopRecord(**r) for r in saved["records"] if r["iteration"] < start]
        self.controllers = load_controllers(out / "controllers.npz")
        if self.settings.revert_on_rise and start > 0:
            kept = load_controllers(out / "kept_controllers.npz")
            last = {r.condition: r for r in self.records if r.iteration == start - 1}
            for j, c in enumerate(self.conditions):
                self.kept[j] = (kept[j], {k: getattr(last[c], k) for k in EVALUATION_KEYS + ("success_probability",)
                                          if getattr(last[c], k) is not None})
                self.fraction[j] = last[c].step_fraction

    def save(self, out, completed):
        if completed == 0:
            save_controllers(out / "controllers_it00.npz", self.controllers)
            return
        if self.settings.revert_on_rise:
            save_controllers(out / "kept_controllers.npz", [k[0] for k in self.kept])
        save_controllers(out / f"controllers_it{completed:02d}.npz", self.controllers)
        save_controllers(out / "controllers.npz", self.controllers)

    def history(self):
        return {}

    # --- the iterations ----------------------------------------------------------------------
    def _eval_seed(self, seeds, i, j):
        # a guarded run compares evaluations across iterations: on common random numbers (the same
        # starts and measurement noise every iteration) a rise is the controller's, not the draw's
        return int(seeds[0 if self.settings.revert_on_rise else i, j, 0])

    def _evaluate(self, seeds, i, j, ctl, events):
        """Evaluate ``ctl``; with ``revert_on_rise`` return the controller to step from and its evaluation."""
        c = self.conditions[j]
        ev = evaluate_controller(self.env, ctl, c, self.settings.evaluation_rollouts, self._eval_seed(seeds, i, j))
        if not self.settings.revert_on_rise or self.kept[j] is None:
            return ctl, ev
        prev_ctl, prev_ev = self.kept[j]
        margin = 2.0 * float(np.hypot(ev["true_cost_se"], prev_ev["true_cost_se"]))
        if ev["true_cost"] > prev_ev["true_cost"] + margin:
            self.fraction[j] /= 2.0
            events.append(f"step-reverted: the true cost rose from {prev_ev['true_cost']:.6g} to {ev['true_cost']:.6g} "
                          f"(by more than {margin:.3g}, two standard errors); back to the controller before the step, "
                          f"the next step {self.fraction[j]:g} of EM's")
            return prev_ctl, prev_ev
        self.fraction[j] = min(1.0, 2.0 * self.fraction[j])
        return ctl, ev

    def begin(self, seeds):
        pass

    def iterate(self, i, seeds):
        s, dyn = self.settings, self.dynamics
        fitted_on = {}
        for j, c in enumerate(self.conditions):
            with in_condition(c):
                events: list[str] = []
                ctl, ev = self._evaluate(seeds, i, j, self.controllers[j], events)
                self.kept[j] = (ctl, ev)
                # the fit's rollouts explore at least at the exploration variance (SPEC §2.5: it helps the
                # identification more than more rollouts); the evaluation above uses the controller as is
                explorer = with_exploration(ctl, dyn.exploration_variance) if dyn.exploration_variance else ctl
                t0 = time.perf_counter()
                traj = sample_rollouts(self.env, explorer, [c], s.rollouts_per_condition, seed=int(seeds[i, j, 1]))
                t_sample = time.perf_counter() - t0
                traj, dropped = drop_nonfinite(traj)
                if dropped:
                    events.append(dropped)
                    log.warning("%s", dropped)
                t0 = time.perf_counter()
                fitted = self.fitters[j].fit(traj)
                t_fit = time.perf_counter() - t0
                y = cost_channel_values(traj.costs, dyn.cost_channel, dyn.cost_scale)[:, :, None]
                # the data mode conditions on the rollouts' costs, so its θ^i is the controller that
                # produced them (the explorer), not the one it was derived from
                start_ctl = explorer if s.mode == "data" else ctl
                new, hist = self.optimizer.fit(
                    fitted.model_, start_ctl, y=y, iterations=s.inner_iterations,
                    rng=np.random.default_rng(int(seeds[i, j, 2])), cost=self.costs[c],
                )
                if self.fraction[j] < 1.0:
                    # half steps after a reverted one: F and e part of the way, Σ the EM solution's
                    f = self.fraction[j]
                    new = new.with_params(F=ctl.F + f * (new.F - ctl.F), e=ctl.e + f * (new.e - ctl.e))
                if s.clamp_to_action_bounds:
                    new, clamped = clamp_to_action_bounds(new, fitted.model_, *self.action_bounds)
                    if clamped:
                        events.append(f"clamped: {clamped} (step, action component) pairs held at the action bounds")
                self.controllers[j] = new
                em_dicts = hist.to_dicts()
                seconds = {"sampling": t_sample, "fit": t_fit}
                for key in ("build", "estep", "mstep", "covariance"):
                    seconds[key] = float(sum(it["seconds"][key] for it in em_dicts))
                self.records.append(LoopRecord(
                    i, c, trace_sum=float(np.sum(ctl.chol**2)), em=em_dicts, fit_report=getattr(fitted, "report_", None),
                    reference=self.refs.get(c), seconds=seconds, events=events, step_fraction=self.fraction[j], **ev,
                ))
                fitted_on[c] = traj
        return fitted_on

    def finish(self, iterations, seeds):
        if any(r.iteration == iterations for r in self.records):
            return False
        for j, c in enumerate(self.conditions):
            events: list[str] = []
            self.controllers[j], ev = self._evaluate(seeds, iterations, j, self.controllers[j], events)
            self.records.append(LoopRecord(iterations, c, trace_sum=float(np.sum(self.controllers[j].chol ** 2)),
                                           reference=self.refs.get(c), events=events,
                                           step_fraction=self.fraction[j], **ev))
        return True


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
    env : the true, noisily measured system (a task's environment)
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
    iterations = check_iterations(iterations)
    step = EMStep(optimizer, env, controller0, dynamics_settings, conditions)
    records = run_loop(step, iterations, out_dir, progress, on_iteration, seed=optimizer.settings.seed)
    return step.controllers, records
