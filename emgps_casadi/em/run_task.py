"""EM on a task file (``emgps em``): the settings, the starting controllers, the run, its figure and summary.

:func:`run_em_task` takes plain arguments and checks every one before any work, each message
starting with the argument's or the setting's name (``iterations:``, ``rollouts_per_condition:``)
so that a caller such as the command line can name its own flag instead.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..config import Task, load_task
from ..dynamics import DynamicsSettings
from ..errors import check_at_least, check_positive
from ..files import output_folder
from ..learning_loop.run_folder import chosen_conditions
from ..tasks import system_of
from .figures import plot_em_history
from .loop import LoopRecord
from .optimizer import EMTrajectoryOptimizer
from .settings import EMSettings


@dataclass(frozen=True)
class EMTaskResult:
    """What :func:`run_em_task` ran and measured."""

    out: Path
    """The run's folder: ``history.json``, ``controllers.npz``, the rollouts and ``em_history.png``."""
    settings: EMSettings
    iterations: int
    records: list[LoopRecord]
    """Per iteration (0: the starting controller) and condition."""
    reference_names: dict
    """What the task's system calls its two yardsticks (:attr:`~emgps_casadi.tasks.System.reference_names`)."""

    def summary_lines(self) -> list[str]:
        """The true cost before and after, each condition's success and yardsticks, and where the files are."""
        s, names = self.settings, self.reference_names
        first = np.mean([r.true_cost for r in self.records if r.iteration == 0])
        last = [r for r in self.records if r.iteration == self.iterations]
        success = ", ".join(f"condition {r.condition}: {r.success_rate:.0%}"
                            + ("" if r.success_probability is None else f" (exact {r.success_probability:.1%})")
                            for r in last)
        lines = [f"true cost-to-go {first:.4g} -> {np.mean([r.true_cost for r in last]):.4g} after {self.iterations} "
                 f"EM iterations ({s.step_rule} step, {s.mode} mode); success {success}"]
        lines += [f"  condition {r.condition}: {names['oracle']} {r.reference['oracle']:.4g}, {names['lqr']} "
                  f"{r.reference['lqr']:.4g} (expected costs)" for r in last if r.reference]
        return lines + [f"results in {self.out}/ (history.json, controllers.npz, rollouts_*.npz, em_history.png)"]


def run_em_task(task: str | Path | Task, out: str | Path, *, iterations: int | None = None,
                condition: int | None = None, start: str = "drift", variance: float | None = None,
                settings: Mapping | None = None, dynamics: Mapping | None = None,
                progress: bool = False) -> EMTaskResult:
    """Run EM's loop on the true, noisily measured system of ``task`` (a task file or a Task) into ``out``.

    Every iteration samples rollouts, refits the dynamics with the true states latent, takes an EM
    step and measures the controller on fresh rollouts; a folder holding an interrupted run of the
    same configuration resumes it.

    Parameters
    ----------
    out : the run's folder, created (or resumed) once every argument has been checked
    iterations : EM iterations (default: the task's)
    condition : only this condition (default: all)
    start, variance : each condition's starting controller
        (:meth:`~emgps_casadi.tasks.System.initial_controller`; ``variance`` defaults to the
        system's :attr:`~emgps_casadi.tasks.System.initial_variance`)
    settings : :class:`EMSettings` fields that change the task's system's defaults
        (:attr:`~emgps_casadi.tasks.System.em_defaults`); ``step_rule="paper"`` starts from
        :meth:`EMSettings.paper`
    dynamics : :class:`~emgps_casadi.dynamics.DynamicsSettings` fields that change the task's
        (:meth:`~emgps_casadi.dynamics.DynamicsSettings.for_task`)
    progress : show a progress bar
    """
    task = task if isinstance(task, Task) else load_task(task)
    settings, dynamics = dict(settings or {}), dict(dynamics or {})
    iterations = task.iterations if iterations is None else iterations
    check_at_least("iterations", iterations, 1)
    # these in the words of iterations' ("must be at least"); EMSettings checks its other fields itself
    check_at_least("rollouts_per_condition", settings.get("rollouts_per_condition"), 1)
    check_at_least("evaluation_rollouts", settings.get("evaluation_rollouts"), 2)  # a standard error needs two
    check_at_least("seed", settings.get("seed"), 0)
    system = system_of(task)
    variance = system.initial_variance if variance is None else variance
    check_positive("variance", variance)  # the system's default is a number: None cannot reach here
    conditions = chosen_conditions(condition, len(task.conditions))
    em = EMSettings.for_task(task, paper=settings.get("step_rule") == "paper", **settings)
    out = output_folder(out)
    env = system.make_env()
    each = range(len(task.conditions)) if conditions is None else conditions
    controller0 = [system.initial_controller(start, variance, c) for c in each]
    dyn = DynamicsSettings.for_task(task, **dynamics)
    opt = EMTrajectoryOptimizer(system.cost(each[0]), em, cost_channel=dyn.cost_channel,
                                tested_action=system.tested_action())
    _, records = opt.run(env, controller0, iterations, dynamics_settings=dyn, conditions=conditions, out_dir=out,
                         progress=progress)
    fig = plot_em_history(records, title=f"{task.name}: EM, {em.step_rule} step, mode {em.mode}")
    fig.savefig(out / "em_history.png", dpi=110)
    return EMTaskResult(out, em, iterations, records, system.reference_names)
