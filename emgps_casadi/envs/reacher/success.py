"""The Reacher's success test [fill], in the form of SPEC §10 (SPEC §12).

A rollout succeeds if the fingertip lies within ``radius`` (0.02 m) of the target at the tested
state ``x_{K−1}`` (0-based ``states[K−1]`` of ``K+1``) and the tested action is small,
``‖u_{K−2}‖ ≤ action_radius`` (0.2; 0-based ``actions[K−2]``, the action that produced it).

Why not the last state and action (SPEC §10's reason): the last action enters no costed state of
the point mass, so every LQR-like controller sets it to ≈ 0 and a test on it would pass
controllers that amplify the noise everywhere else. On the Reacher it enters only ``x_K``, and
the fingertip there only through one step of integration (``Δq ≈ ½ q̈ dt²``), so its gain is
small on every controller (noise-blind iLQR at ϖ = 1e-2: ``‖F_{K−1}‖ ≈ 0.9`` against 4–7 the
steps before). The step before is an ordinary holding step: there the fingertip must sit on the
target and the torque be small, which a controller passes only if it does not amplify the
measurement noise (SPEC §12: noise-aware iLQG 100 %, noise-blind iLQR about 10 %).
"""

from __future__ import annotations

import numpy as np

from ...costs import TestedAction
from ...errors import UsageError, check_positive, finite_array
from .model import ReacherGeometry, fingertip

SUCCESS_RADIUS = 0.02
"""Metres: the fingertip's largest distance from the target at ``x_{K−1}``."""
ACTION_RADIUS = 0.2
"""The largest ``‖u_{K−2}‖`` (torques are in [−1, 1])."""


def reacher_success(states, actions, target, radius: float = SUCCESS_RADIUS, action_radius: float = ACTION_RADIUS,
                    geometry: ReacherGeometry | None = None):
    """Return whether each rollout succeeds (a bool, or ``[N]`` bools for batches).

    ``states`` is ``[K+1, 4]`` or ``[N, K+1, 4]`` (true states), ``actions`` ``[K, 2]`` or
    ``[N, K, 2]`` (as applied), ``target`` ``[2]`` or ``[N, 2]``; ``K ≥ 2``.
    """
    X = np.asarray(states, dtype=float)
    U = np.asarray(actions, dtype=float)
    single = X.ndim == 2
    if single:
        X, U = X[None], U[None]
    if X.ndim != 3 or X.shape[2] != 4:
        raise UsageError(f"states must have shape (K+1, 4) or (N, K+1, 4), got {np.shape(states)}")
    N, K = X.shape[0], X.shape[1] - 1
    if K < 2:
        raise UsageError(f"the success test needs K ≥ 2 steps (states of K+1 ≥ 3 rows), got {X.shape[1]} rows")
    if U.shape != (N, K, 2):
        raise UsageError(f"actions must have shape {(N, K, 2)[1 if single else 0:]} to match states {np.shape(states)}, "
                         f"got {np.shape(actions)}")
    t = finite_array("target", target)
    if t.shape not in ((2,), (N, 2)):
        raise UsageError(f"target must have shape (2,) or ({N}, 2), got {t.shape}")
    check_positive("radius", radius)
    check_positive("action_radius", action_radius)
    # only the tested state and action need be finite
    rows, prefix = (0, "") if single else (slice(None), ":, ")  # a message names the caller's index
    finite_array(f"states[{prefix}{K - 1}]", X[rows, K - 1])
    finite_array(f"actions[{prefix}{K - 2}]", U[rows, K - 2])
    kw = {} if geometry is None else {"geometry": geometry}
    dist = np.linalg.norm(fingertip(X[:, K - 1], **kw) - t, axis=-1)
    ok = (dist <= radius) & (np.linalg.norm(U[:, K - 2], axis=-1) <= action_radius)
    return bool(ok[0]) if single else ok


class ReacherSuccessTest:
    """The Reacher's success test over a batch of rollouts, each judged against its condition's target.

    ``targets [C, 2]`` are the conditions' targets; a rollout of condition ``c`` (its
    ``traj.condition``) passes :func:`reacher_success` with ``targets[c]`` on the applied actions
    (``traj.applied``: clipped to ``[−1, 1]``, as the yardsticks are judged).
    """

    def __init__(self, targets, radius: float = SUCCESS_RADIUS, action_radius: float = ACTION_RADIUS,
                 geometry: ReacherGeometry | None = None):
        t = finite_array("targets", targets, shape=(None, 2))
        self.targets, self.radius, self.action_radius, self.geometry = t, float(radius), float(action_radius), geometry

    def _targets(self, traj) -> np.ndarray:
        c = np.asarray(traj.condition, dtype=int)
        if c.size and (c.min() < 0 or c.max() >= len(self.targets)):
            raise UsageError(f"rollouts of condition {int(c.max())}, but the success test knows {len(self.targets)} targets")
        return self.targets[c]

    def tested_action(self, K: int, nu: int = 2):
        """Return the tested action ``u_{K−2}`` (0-based ``actions[:, K−2]``) and its ball ``‖u‖ ≤ action_radius``."""
        if K < 2:
            raise UsageError(f"the success test needs K ≥ 2 steps, got K = {K}")
        return TestedAction(K - 2, np.zeros(nu), np.eye(nu) / self.action_radius**2)

    def passes(self, traj) -> np.ndarray:
        """Per rollout, whether it passes [N] (bool)."""
        return np.asarray(reacher_success(traj.states, traj.applied, self._targets(traj), self.radius,
                                          self.action_radius, self.geometry), dtype=bool).reshape(-1)

    def distance(self, traj) -> np.ndarray:
        """Per rollout, the fingertip's true distance to the target at the tested state ``x_{K−1}`` [N]."""
        K = traj.K
        kw = {} if self.geometry is None else {"geometry": self.geometry}
        return np.linalg.norm(fingertip(traj.states[:, K - 1], **kw) - self._targets(traj), axis=-1)
