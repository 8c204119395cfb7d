"""The GPS loop shared by the three baselines: sample → fit dynamics → C-step → S-step (SPEC §8–9).

Each iteration, for every condition: ``S`` rollouts of the local controller (GPS:PI: of the
global policy from iteration 1 on), a dynamics fit (the model-based two) and the policy's
linearisation on the samples' states (the two that constrain against it); then, for GPS:MD, one
step multiplier for all conditions from their averaged improvements (GPS's ``_stepadjust``,
:func:`.mdgps.adjust_steps`); then each condition's C-step; then one S-step trains the global
policy on the new local controllers' actions at all the samples (GPS; at iteration 0 the policy
first imitates the initial controllers). After every iteration the local controllers and the
global policy are evaluated on fresh rollouts of the true system (SPEC §10): true cost-to-go,
the paper's success test, the distance at the tested state, beside the exact-model optimum and
the noise-blind LQR.

Every controller and policy here acts on the measured states (SPEC §1), and so does the policy linearisation
(GPS fits it on the samples' states, the true ones in its simulators). Departure from GPS: a
rollout with non-finite states or costs (a simulator overflow) is dropped from the iteration and
recorded in its events, where GPS would pass the NaN on to every fit.

The baselines' :class:`GPSStep` plugs into the skeleton every learning loop shares
(:mod:`emgps_casadi.learning_loop`), EM's too. With ``out_dir`` each iteration is checkpointed atomically (``history.json``,
``controllers.npz``, ``policy.pt``, ``state.npz``, the rollouts), and an interrupted run resumes
after its last completed iteration; a folder that holds a run with other settings is refused,
naming the first setting that differs.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import NamedTuple, Sequence

import numpy as np

from ..config import Task, to_dict
from ..controllers import LinearGaussianController, save_controllers
from ..dynamics import DynamicsFitter, DynamicsSettings
from ..learning_loop import as_saved, check_iterations, evaluate_controller, in_condition, reference_costs, run_loop
from ..learning_loop import run_folder
from ..policy import GaussianMLPPolicy, PolicyLearner, for_condition, targets_from_controllers, with_condition_inputs
from ..rollouts import Trajectories, drop_nonfinite, sample_rollouts
from . import mdgps, pigps, pilqr_gps
from .linearize import linearize_policy
from .settings import GPSSettings
from .state import load_states, save_states
from ..tasks import system_class, system_of
from ..errors import UsageError

ALGORITHM_MODULES = {"gps-pi": pigps, "gps-ilqg": pilqr_gps, "gps-md": mdgps}


@dataclass
class GPSRecord:
    """One condition after one iteration of a GPS baseline (iteration 0: before any update)."""

    iteration: int
    condition: int
    controller: dict
    """The local controller's true cost-to-go (mean, s.e.), success rate and distance on fresh rollouts."""
    policy: dict | None
    """The same for the global policy (``None`` at iteration 0, before it is trained)."""
    trace_sum: float
    """``Σ_k tr Σ_k`` of the local controller."""
    cstep: dict = field(default_factory=dict)
    """What the C-step did: the KL bound and the KL reached, ``η``, the step multiplier(s), its status."""
    events: list = field(default_factory=list)
    """Every numerical event of the iteration (a KL-LQR search that ended without converging, …), one line each."""
    fit_report: dict | None = None
    reference: dict | None = None
    """Expected costs of the exact-model optimum and the noise-blind LQR from this condition."""
    seconds: dict = field(default_factory=dict)


class GPSResult(NamedTuple):
    """What :func:`run_gps` returns."""

    controllers: list[LinearGaussianController]
    """The final local controllers, one per condition (what EM starts from)."""
    policy: GaussianMLPPolicy
    records: list[GPSRecord]
    policy_fits: list[dict]
    """One entry per S-step: pairs, epochs, objective, seconds."""


def dynamics_settings_for(task: Task, settings: GPSSettings) -> DynamicsSettings:
    """Return the dynamics fit of the baseline: GPS's regression on the measured states and the planned
    actions, or the noise-aware one with the task's own defaults."""
    if settings.identification == "gps":
        # GPS's regression as GPS runs it: none of a system's defaults for the noise-aware fit
        return DynamicsSettings.for_task(task, method="naive", fit_actions="planned",
                                         buffer_length=DynamicsSettings.buffer_length)
    return DynamicsSettings.for_task(task)


def resolved(settings: GPSSettings, task: Task, name: str):
    """Return the setting ``name``: as set, else the task's system's GPS default
    (:attr:`~emgps_casadi.tasks.System.gps_defaults`), else the algorithm's (:meth:`GPSSettings.resolved`)."""
    value = getattr(settings, name)
    if value is None:
        value = system_class(task.system).gps_defaults.get(name)
    return settings.resolved(name) if value is None else value


def initial_controller(task: Task, settings: GPSSettings, condition: int | None = None) -> LinearGaussianController:
    """Return the initial local controller of the settings' ``initialisation`` and ``initial_variance``
    (aimed at ``condition``'s target where the conditions' targets differ)."""
    return system_of(task).initial_controller(resolved(settings, task, "initialisation"),
                                              float(resolved(settings, task, "initial_variance")), condition)


class GPSStep:
    """A GPS baseline's step in the learning-loop skeleton (:func:`~emgps_casadi.learning_loop.run_loop`).

    Before iteration 0 the initial controllers are evaluated (the records of iteration 0, no
    policy yet); every iteration then samples, fits, updates and trains (the module docstring) and
    evaluates the local controllers and the global policy (the records of iteration ``i + 1``).
    """

    record_type = GPSRecord

    def __init__(self, env, settings: GPSSettings, conditions=None, controller0=None, dynamics_settings=None):
        s = self.settings = settings
        self.env = env
        task = self.task = env.unwrapped.task
        self.conditions = conditions = run_folder.check_conditions(conditions, len(task.conditions))
        algo = self.algo = ALGORITHM_MODULES[s.algorithm]
        dyn = dynamics_settings_for(task, s) if dynamics_settings is None else dynamics_settings
        if controller0 is None:
            controller0 = [initial_controller(task, s, c) for c in conditions]
        ctl0 = [controller0] * len(conditions) if isinstance(controller0, LinearGaussianController) else list(controller0)
        if len(ctl0) != len(conditions):
            raise UsageError(f"controller0: {len(ctl0)} controllers for {len(conditions)} conditions")
        self.states = [algo.initial_state(c, task.horizon) for c in ctl0]
        self.learner = PolicyLearner(task.horizon, s.policy)
        self.fitters = [DynamicsFitter(dyn) for _ in conditions] if algo.MODEL_BASED else None
        self.buffer_length = dyn.buffer_length
        system = system_of(task)
        self.costs = {c: system.cost(c) for c in conditions}  # each condition's (its own target, SPEC §12)
        self.inputs = {c: system.policy_input(c) for c in conditions}  # what the policy sees from each (SPEC §12)
        self.records: list[GPSRecord] = []
        self.policy_fits: list[dict] = []
        self.config = as_saved({"algorithm": s.algorithm, "settings": s.to_dict(),
                                "dynamics": dyn.to_dict() if algo.MODEL_BASED else None, "task": to_dict(task),
                                "conditions": conditions})
        self.description = s.algorithm
        self.refs = reference_costs(task, conditions) or {}

    @property
    def controllers(self) -> list[LinearGaussianController]:
        return [st.controller for st in self.states]

    # --- the folder --------------------------------------------------------------------------
    def resume_files(self, out, start):
        return [out / "controllers.npz", out / "state.npz"] + ([out / "policy.pt"] if start > 0 else [])

    def restore(self, out, saved, start):
        self.records = [GPSRecord(**r) for r in saved["records"]]
        self.policy_fits = saved["policy_fits"]
        self.states = load_states(out / "state.npz")
        if start > 0:
            self.learner.warm_start(GaussianMLPPolicy.load(out / "policy.pt"))

    def save(self, out, completed):
        save_controllers(out / "controllers.npz", self.controllers)
        save_controllers(out / f"controllers_it{completed:02d}.npz", self.controllers)
        save_states(out / "state.npz", self.states)
        if hasattr(self.learner, "policy_"):
            self.learner.policy_.save(out / "policy.pt")

    def history(self):
        return {"policy_fits": self.policy_fits}

    # --- the iterations ----------------------------------------------------------------------
    def _seen(self, c):
        return for_condition(self.learner.policy_, self.inputs[c])

    def _evaluate(self, seeds, i, infos=None, events=None, reports=None, seconds=None):
        n = self.settings.evaluation_rollouts
        for j, c in enumerate(self.conditions):
            t0 = time.perf_counter()
            ctl = self.states[j].controller
            ev_c = evaluate_controller(self.env, ctl, c, n, int(seeds[i, j, 2]))
            ev_p = (None if not hasattr(self.learner, "policy_")
                    else evaluate_controller(self.env, self._seen(c), c, n, int(seeds[i, j, 3])))
            sec = dict(seconds[j]) if seconds else {}
            sec["evaluation"] = time.perf_counter() - t0
            self.records.append(GPSRecord(i, c, ev_c, ev_p, float(np.sum(ctl.chol**2)),
                                          cstep=infos[j] if infos else {}, events=events[j] if events else [],
                                          fit_report=reports[j] if reports else None, reference=self.refs.get(c),
                                          seconds=sec))

    def _fit_policy(self, batch, stage, i):
        # the S-step: the global policy on the local controllers' actions at all the samples (GPS)
        self.learner.fit(*with_condition_inputs(targets_from_controllers(
            batch, {c: st.controller for c, st in zip(self.conditions, self.states)}), self.inputs))
        self.policy_fits.append({"iteration": i, "stage": stage, **self.learner.history_[-1]._asdict()})

    def begin(self, seeds):
        self._evaluate(seeds, 0)

    def iterate(self, i, seeds):
        s, algo, task, conditions = self.settings, self.algo, self.task, self.conditions
        K = task.horizon
        samples, models, reports, seconds = {}, {}, [None] * len(conditions), [{} for _ in conditions]
        dropped_events = [[] for _ in conditions]
        for j, c in enumerate(conditions):
            with in_condition(c):
                # GPS:PI samples the global policy once it exists (GPS's sample_on_policy)
                sampler = (self._seen(c) if algo.ON_POLICY and hasattr(self.learner, "policy_")
                           else self.states[j].controller)
                t0 = time.perf_counter()
                samples[c] = sample_rollouts(self.env, sampler, [c], int(resolved(s, task, "rollouts_per_condition")),
                                             seed=int(seeds[i, j, 0]))
                seconds[j]["sampling"] = time.perf_counter() - t0
                samples[c], dropped = drop_nonfinite(samples[c])  # a simulator overflow: go on without them
                if dropped:
                    dropped_events[j].append(dropped)
                if self.fitters:
                    t0 = time.perf_counter()
                    fitted = self.fitters[j].fit(samples[c])
                    models[c], reports[j] = fitted.model_, getattr(fitted, "report_", None)
                    seconds[j]["fit"] = time.perf_counter() - t0
        batch = Trajectories.concatenate([samples[c] for c in conditions])  # the S-step's inputs
        if not hasattr(self.learner, "policy_"):
            # iteration 0: the policy first imitates the initial controllers (GPS)
            t0 = time.perf_counter()
            self._fit_policy(batch, "imitation", i)
            for sec in seconds:
                sec["imitation"] = (time.perf_counter() - t0) / len(conditions)
        lins = [None] * len(conditions)
        if algo.NEEDS_LINEARIZATION:
            for j, c in enumerate(conditions):
                t0 = time.perf_counter()
                X = samples[c].observations[:, :K]
                rows = np.tile(np.arange(K), X.shape[0])  # linearize_policy's rows are (n, k), k fastest
                seen = self._seen(c)
                lins[j] = linearize_policy(lambda x: seen.mean(x, rows), X, self.learner.policy_.cov,
                                           s.linearization_prior_strength)
                seconds[j]["linearization"] = time.perf_counter() - t0
        step_infos = [{} for _ in conditions]
        if algo.SHARED_STEP_RULE:
            # one multiplier for all conditions, from their averaged improvements (GPS, SPEC §8)
            self.states, step_infos = algo.adjust_steps(self.states, [models.get(c) for c in conditions], lins,
                                                        [self.costs[c] for c in conditions], s)
        infos, events = [], []
        for j, c in enumerate(conditions):
            t0 = time.perf_counter()
            with in_condition(c):
                self.states[j], info = algo.c_step(self.states[j], samples[c], s, model=models.get(c),
                                                   linearization=lins[j], cost=self.costs[c], iteration=i)
            info = {**step_infos[j], **info}
            ev = list(dropped_events[j])
            if info.get("status") not in (None, "converged", "inactive", "pi2"):
                ev.append(f"kl-lqr: the η search ended with status {info['status']!r}")
            infos.append(info)
            events.append(ev)
            seconds[j]["cstep"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        self._fit_policy(batch, "s-step", i)
        for sec in seconds:
            sec["sstep"] = (time.perf_counter() - t0) / len(conditions)
        self._evaluate(seeds, i + 1, infos, events, reports, seconds)
        return samples

    def finish(self, iterations, seeds):
        return False


def run_gps(
    env,
    settings: GPSSettings | None = None,
    iterations: int | None = None,
    conditions: Sequence[int] | None = None,
    controller0=None,
    dynamics_settings: DynamicsSettings | None = None,
    out_dir=None,
    progress: bool = False,
) -> GPSResult:
    """Run a GPS baseline on ``env`` (see the module docstring).

    Parameters
    ----------
    env : the true, noisily measured system (a task's environment), or a Task to build one of
    settings : GPSSettings (its ``algorithm`` picks GPS:PI, GPS:iLQG or GPS:MD)
    iterations : number of iterations (default: the task's ``iterations``)
    conditions : condition indices (default: all of the task's)
    controller0 : initial local controller(s) (default: :func:`initial_controller`)
    dynamics_settings : overrides the fit of :func:`dynamics_settings_for`
    out_dir : checkpoint folder (resumable)
    progress : show a progress bar
    """
    s = GPSSettings() if settings is None else settings
    if isinstance(env, Task):
        env = system_of(env).make_env()
    task = env.unwrapped.task
    iterations = check_iterations(task.iterations if iterations is None else iterations)
    step = GPSStep(env, s, conditions, controller0, dynamics_settings)
    records = run_loop(step, iterations, out_dir, progress, seed=s.seed)
    return GPSResult(step.controllers, step.learner.policy_, records, step.policy_fits)
