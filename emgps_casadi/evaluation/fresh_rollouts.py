"""What every learning loop measures after its updates: fresh rollouts of the true system (SPEC §10)."""

from __future__ import annotations

from .success_test import summarize
from ..rollouts import sample_rollouts
from ..tasks import system_of

EVALUATION_KEYS = ("true_cost", "true_cost_se", "final_distance", "success_rate")

EVALUATION_ROLLOUTS = 50
"""Fresh rollouts per condition of every loop's evaluation by default (EM's, the baselines',
EM-GPS's policy): a standard error of about 14 % of the cost's spread."""


def evaluate_controller(env, controller, condition: int, n: int, seed) -> dict:
    """Return the true cost-to-go (mean, s.e.), success rate and distance of ``controller`` on ``n`` fresh rollouts.

    Where the task's system gives one (an exact linear model and the paper's test), the exact
    ``success_probability`` of a linear-Gaussian controller comes beside the count
    (:meth:`~emgps_casadi.tasks.System.success_probability`).
    """
    system = system_of(env.unwrapped.task)
    traj = sample_rollouts(env, controller, [condition], n, seed=seed)
    m = summarize(traj, system.success_test())
    out = {k: m[k] for k in EVALUATION_KEYS}
    exact = system.success_probability(controller, condition)
    if exact is not None:
        out["success_probability"] = exact
    return out


def reference_costs(task, conditions) -> dict[int, dict] | None:
    """Return per condition the yardsticks' expected costs (SPEC §10, §12): :meth:`System.reference_costs`.

    The point mass: the exact-model optimum and the noise-blind LQR; the Reacher: noise-aware
    iLQG and noise-blind iLQR by Monte Carlo. ``None`` when the task's system has none.
    """
    system = system_of(task)
    refs = {c: system.reference_costs(c) for c in conditions}
    return None if all(r is None for r in refs.values()) else refs
