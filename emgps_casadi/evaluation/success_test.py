"""The paper's success test and the cost metrics of a batch of rollouts (SPEC §10).

The paper (§5.3) counts an experiment as a success when, in its 1-based indices (states
``x_1 … x_{K+1}``, actions ``u_1 … u_K``), the true position ``x_K`` lies in the ellipse centred
on the target ``[5, 20]`` with radii ``(0.8, 2.0)`` and the action ``u_{K-1}`` in the ellipse
centred ``[0, 0]`` with radii ``(0.4, 1.5)``. In the 0-based arrays of
:class:`~emgps_casadi.rollouts.Trajectories` that is ``states[:, K-1]`` and ``actions[:, K-2]``.

Why not the last state and action: the last action ``u_K`` enters no costed state, so every
LQR-like controller sets it to about 0, and the noise-blind LQR, which amplifies the measurement
noise at the end of the horizon (``|u_{K-1}| ≈ 11``), would "succeed" 85 % of the time; with
the paper's indices it succeeds 0.1 % and the exact-model optimum 72 % (SPEC §10).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..costs import TestedAction
from ..rollouts import Trajectories
from ..errors import UsageError, finite_array


@dataclass(frozen=True)
class SuccessTest:
    """The two ellipses of the paper's success test (defaults: paper §5.3, SPEC §10)."""

    position_center: tuple[float, float] = (5.0, 20.0)
    position_radii: tuple[float, float] = (0.8, 2.0)
    action_center: tuple[float, float] = (0.0, 0.0)
    action_radii: tuple[float, float] = (0.4, 1.5)

    def __post_init__(self):
        for name in ("position_radii", "action_radii"):
            if np.any(finite_array(name, getattr(self, name), shape=(2,)) <= 0):
                raise UsageError(f"{name}: need two positive radii, got {getattr(self, name)!r}")
        for name in ("position_center", "action_center"):
            finite_array(name, getattr(self, name), shape=(2,))

    def passes(self, traj: Trajectories) -> np.ndarray:
        """Return, per rollout, whether it passes this test [N] (bool): a task's success test (SPEC §12)."""
        return success(traj, self)

    def distance(self, traj: Trajectories) -> np.ndarray:
        """Return the true distance to the target at the tested state [N]."""
        return final_distance(traj, self)

    def tested_action(self, K: int, nu: int = 2) -> TestedAction:
        """Return the action ellipse on ``u_{K−1}`` (0-based ``actions[:, K−2]``) over the first two actions."""
        if K < 2:
            raise UsageError(f"the success test needs a horizon K >= 2, got K = {K}")
        center, metric = np.zeros(nu), np.zeros((nu, nu))
        center[:2] = self.action_center
        metric[:2, :2] = np.diag(1.0 / np.asarray(self.action_radii, float) ** 2)
        return TestedAction(K - 2, center, metric)

    @classmethod
    def for_task(cls, task) -> "SuccessTest":
        """Return the paper's radii centred on the task's target position and action."""
        return cls(position_center=tuple(float(v) for v in task.cost.x_target[:2]),
                   action_center=tuple(float(v) for v in task.cost.u_target[:2]))


def _inside(points: np.ndarray, center, radii) -> np.ndarray:
    z = (points - np.asarray(center, dtype=float)) / np.asarray(radii, dtype=float)
    return np.sum(z**2, axis=-1) <= 1.0


def tested_state_and_action(traj: Trajectories) -> tuple[np.ndarray, np.ndarray]:
    """Return the true positions ``x_K`` [N, 2] and actions ``u_{K-1}`` [N, 2] the success test looks at."""
    K = traj.K
    if K < 2:
        raise UsageError(f"the success test needs a horizon K >= 2, got K = {K}")
    return traj.states[:, K - 1, :2], traj.actions[:, K - 2, :2]


def success(traj: Trajectories, test: SuccessTest | None = None) -> np.ndarray:
    """Return, per rollout, whether it passes the paper's success test [N] (bool)."""
    test = SuccessTest() if test is None else test
    x, u = tested_state_and_action(traj)
    return _inside(x, test.position_center, test.position_radii) & _inside(u, test.action_center, test.action_radii)


def final_distance(traj: Trajectories, test: SuccessTest | None = None) -> np.ndarray:
    """Return ``|p_K − p*|`` [N]: the true distance to the target at the state of the success test."""
    test = SuccessTest() if test is None else test
    x, _ = tested_state_and_action(traj)
    return np.linalg.norm(x - np.asarray(test.position_center), axis=1)


def summarize(traj: Trajectories, test=None) -> dict:
    """Return the metrics of a batch: true cost-to-go (mean, s.e., median, quartiles), success rate, distance.

    ``test`` is a task's success test (anything with ``passes(traj)`` and ``distance(traj)``, SPEC §12);
    the paper's :class:`SuccessTest` when ``None``.
    """
    test = SuccessTest() if test is None else test
    ctg = traj.cost_to_go()
    n = ctg.size
    ok = test.passes(traj)
    q1, med, q3 = np.percentile(ctg, [25, 50, 75])
    return {
        "n": int(n),
        "true_cost": float(ctg.mean()),
        "true_cost_se": float(ctg.std(ddof=1) / np.sqrt(n)) if n > 1 else 0.0,
        "cost_median": float(med),
        "cost_q1": float(q1),
        "cost_q3": float(q3),
        "success": int(ok.sum()),
        "success_rate": float(ok.mean()),
        "final_distance": float(test.distance(traj).mean()),
    }
