"""A GPS baseline or EM-GPS on a task file (``emgps run``): the run, its learning curve and summary.

EM-GPS starts from a baseline's final local controllers: a baseline run first into
``out/baseline``, or a finished one (``from_dir``). :func:`run_gps_task` takes plain arguments and
checks every one before any work, each message starting with the argument's or the setting's
name (``iterations:``, ``initial_variance:``) so that the command line can name its own flag.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

from ..config import Task, load_task
from ..controllers import load_controllers
from ..em import EMSettings
from ..errors import UsageError, check_at_least, check_positive
from ..files import output_folder
from ..learning_loop.run_folder import chosen_conditions, finished_run
from ..tasks import system_of
from .emgps import EMGPS_ALGORITHMS, EMGPSSettings, run_emgps
from .learning_curves import emgps_rows, plot_gps_history
from .loop import run_gps
from .settings import GPSSettings


@dataclass(frozen=True)
class GPSTaskResult:
    """What :func:`run_gps_task` ran and measured."""

    out: Path
    """The run's folder: ``history.json``, ``controllers.npz``, ``policy.pt`` and ``learning_curve.png``."""
    rows: list[dict]
    """The learning curve's rows (:func:`~emgps_casadi.gps.learning_curves.plot_gps_history`)."""
    reference_names: dict
    """What the task's system calls its two yardsticks (:attr:`~emgps_casadi.tasks.System.reference_names`)."""

    def summary_lines(self) -> list[str]:
        """Per condition: the local controller and the global policy after the last iteration; where the files are."""
        last = max(r["iteration"] for r in self.rows)
        names, lines = self.reference_names, []
        for r in (r for r in self.rows if r["iteration"] == last and r["policy"]):
            ref = r["reference"]
            ref_s = f" ({names['oracle']} {ref['oracle']:.4g}, {names['lqr']} {ref['lqr']:.4g})" if ref else ""
            lines.append(f"condition {r['condition']} after {last} iterations: local controller "
                         f"{r['controller']['true_cost']:.4g}, global policy {r['policy']['true_cost']:.4g}{ref_s}; "
                         f"policy success {r['policy']['success_rate']:.0%}, final distance "
                         f"{r['policy']['final_distance']:.2f}")
        return lines + [f"results in {self.out}/ (history.json, controllers.npz, policy.pt, learning_curve.png)"]


def _baseline_controllers(source: Path, baseline: str, conditions):
    """Return the final local controllers of the finished baseline run in ``source`` and their conditions."""
    hist = finished_run(source, "from_dir", needs=("controllers.npz",), algorithm=baseline, what="baseline run")
    saved = hist["conditions"]
    wanted = saved if conditions is None else conditions
    missing = sorted(set(wanted) - set(saved))
    if missing:
        raise UsageError(f"condition: the run in {source} has no condition {missing[0]}")
    ctls = load_controllers(source / "controllers.npz")
    return [ctls[saved.index(c)] for c in wanted], wanted


def run_gps_task(task: str | Path | Task, out: str | Path, algorithm: str, *, iterations: int | None = None,
                 condition: int | None = None, settings: Mapping | None = None, from_dir: str | Path | None = None,
                 em_iterations: int | None = None, step_rule: str | None = None, step_input: bool = False,
                 progress: bool = False) -> GPSTaskResult:
    """Run ``algorithm`` (a GPS baseline or an EM-GPS variant, ``emgps-*``) on ``task`` into ``out``.

    Parameters
    ----------
    task : a task file or a Task
    out : the run's folder (EM-GPS's fresh baseline in ``out/baseline``), created (or resumed) once
        every argument has been checked
    iterations : iterations (default: the task's)
    condition : only this condition (default: all)
    settings : :class:`GPSSettings` fields of the baseline; EM-GPS takes its
        ``rollouts_per_condition``, ``evaluation_rollouts`` and ``seed`` too
    from_dir : EM-GPS only: start from the finished baseline run in this folder
    em_iterations : EM-GPS only: EM iterations (default: ``iterations``)
    step_rule : EM-GPS only: EM's (:attr:`EMSettings.step_rule`; ``"paper"``: :meth:`EMSettings.paper`)
    step_input : EM-GPS only: the global policy also sees k/K
    progress : show a progress bar
    """
    task = task if isinstance(task, Task) else load_task(task)
    settings = dict(settings or {})
    check_at_least("iterations", iterations, 1)
    check_at_least("em_iterations", em_iterations, 1)
    # these in the words of iterations' ("must be at least"); GPSSettings checks its other fields itself
    check_at_least("rollouts_per_condition", settings.get("rollouts_per_condition"), 2)
    check_at_least("evaluation_rollouts", settings.get("evaluation_rollouts"), 2)
    check_positive("initial_variance", settings.get("initial_variance"), allow_none=True)
    conditions = chosen_conditions(condition, len(task.conditions))
    env = system_of(task).make_env()
    if algorithm not in EMGPS_ALGORITHMS:
        if from_dir is not None:
            raise UsageError("from_dir: only the EM-GPS variants (emgps-*) start from a saved baseline")
        gps = GPSSettings(algorithm=algorithm, **settings)
        out = output_folder(out)
        res = run_gps(env, gps, iterations=iterations, conditions=conditions, out_dir=out, progress=progress)
        rows, label = res.records, f"{gps.algorithm} ({gps.identification} fit)"
    else:
        baseline = EMGPS_ALGORITHMS[algorithm]
        sizes = {k: settings[k] for k in ("rollouts_per_condition", "evaluation_rollouts") if k in settings}
        em = EMSettings.for_task(task, paper=step_rule == "paper", **sizes)
        policy = dataclasses.replace(EMGPSSettings().policy, step_input=step_input)
        emgps = EMGPSSettings(em=em, policy=policy,
                              **{k: settings[k] for k in ("seed", "evaluation_rollouts") if k in settings})
        if from_dir is None:
            gps = GPSSettings(algorithm=baseline, **settings)
            out = output_folder(out)
            controllers0 = run_gps(env, gps, iterations=iterations, conditions=conditions, out_dir=out / "baseline",
                                   progress=progress).controllers
        else:
            controllers0, conditions = _baseline_controllers(Path(from_dir), baseline, conditions)
            out = output_folder(out)
        res = run_emgps(env, controllers0, emgps, iterations=em_iterations or iterations, conditions=conditions,
                        out_dir=out, progress=progress)
        rows = emgps_rows(res.em_records, res.policy_records)
        label = f"{algorithm} (EM {em.step_rule} step from {baseline})"
    fig = plot_gps_history(rows, title=f"{task.name}: {label}")
    fig.savefig(out / "learning_curve.png", dpi=110)
    rows = [r if isinstance(r, dict) else r.__dict__ for r in rows]
    return GPSTaskResult(out, rows, system_of(task).reference_names)
