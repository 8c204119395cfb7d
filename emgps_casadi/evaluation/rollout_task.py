"""Rollouts of a simple controller on a task file (``emgps rollout``): saved, plotted and summarised."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..config import Task, load_task
from ..files import output_folder, write_json
from ..learning_loop.run_folder import chosen_conditions
from ..rollouts import Trajectories, sample_rollouts
from ..tasks import system_of
from .plots import plot_trajectories


@dataclass(frozen=True)
class RolloutResult:
    """What :func:`rollout_task` wrote and measured."""

    out: Path
    files: tuple[str, ...]
    """The files written into ``out``."""
    summary: dict
    """``summary.json``: the task, controller, rollouts, seed, mean cost-to-go and median final distance."""

    def summary_lines(self) -> list[str]:
        s = self.summary
        return [f"{s['rollouts']} rollouts of the {s['controller']} controller on {s['task']}: mean cost-to-go "
                f"{s['mean_cost_to_go']:.1f}, median final distance {s['median_final_distance']:.2f}",
                f"results in {self.out}/ ({', '.join(self.files)})"]


def rollout_task(task: str | Path | Task, out: str | Path, *, controller: str, n: int, variance: float,
                 seed: int, condition: int | None = None) -> RolloutResult:
    """Sample ``n`` rollouts per condition (or of ``condition`` only) of the starting controller ``controller``
    (:meth:`~emgps_casadi.tasks.System.initial_controller`, ``Σ = variance·I``, each condition's own) on
    ``task`` (a task file or a Task); write ``rollouts.npz``, ``summary.json`` and, where the success
    test has a position ellipse (the point mass), ``trajectories.png`` into ``out``."""
    task = task if isinstance(task, Task) else load_task(task)
    system = system_of(task)
    env = system.make_env()
    conditions = chosen_conditions(condition, len(task.conditions)) or range(len(task.conditions))
    out = output_folder(out)
    seeds = np.random.SeedSequence(seed).generate_state(len(conditions))
    traj = Trajectories.concatenate([
        sample_rollouts(env, system.initial_controller(controller, variance, c), [c], n, seed=int(s))
        for c, s in zip(conditions, seeds)])
    traj.save(out / "rollouts.npz")
    files = ["rollouts.npz"]
    test = system.success_test()
    if hasattr(test, "position_center"):
        # the paths in the plane of the test's position ellipse (the point mass's positions)
        fig = plot_trajectories(traj, test.position_center, title=f"{task.name}: {controller} controller",
                                radii=test.position_radii)
        fig.savefig(out / "trajectories.png", dpi=110)
        files.append("trajectories.png")
    dist = test.distance(traj)  # at the tested state, as every other report
    summary = {"task": task.name, "controller": controller, "rollouts": int(traj.N), "seed": seed,
               "mean_cost_to_go": float(traj.cost_to_go().mean()), "median_final_distance": float(np.median(dist))}
    write_json(out / "summary.json", summary)
    return RolloutResult(out, (*files, "summary.json"), summary)
