"""A Reacher condition: the arm's initial state and a reachable target (SPEC §12).

Reacher-v5's ``reset`` draws the arm and the target at random; a condition fixes them so
that training and held-out test targets are reproducible. Targets the arm cannot touch are
refused: beyond the straight arm ``l1 + l2``, inside the circle the elbow limit leaves
uncovered, or outside the target's slide range (±0.27 in v5).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ...errors import UsageError, finite_array
from .model import ReacherGeometry, reacher_geometry


def _vector(name: str, value, n: int) -> np.ndarray:
    v = finite_array(name, np.ravel(value), shape=(n,))
    v.setflags(write=False)
    return v


def check_target(target, geometry: ReacherGeometry | None = None) -> np.ndarray:
    """Return ``target`` as a float 2-vector, or raise UsageError if the fingertip cannot reach it."""
    g = reacher_geometry() if geometry is None else geometry
    t = _vector("target", target, 2)
    dist = float(np.hypot(*(t - np.asarray(g.base))))
    tol = 1e-12
    if dist > g.reach + tol:
        raise UsageError(f"target {t.tolist()} is unreachable: {dist:.4g} m from the shoulder, "
                         f"beyond the arm's reach l1 + l2 = {g.reach:.4g} m")
    if dist < g.inner_reach - tol:
        raise UsageError(f"target {t.tolist()} is unreachable: {dist:.4g} m from the shoulder, inside the "
                         f"{g.inner_reach:.4g} m the elbow limit {g.elbow_range} leaves uncovered")
    qt = g.target_qpos(t)
    for axis, (lo, hi), v in zip("xy", g.target_range, qt):
        if not lo <= v <= hi:
            raise UsageError(f"target {t.tolist()} is outside the target's slide range: "
                             f"target_{axis} = {v:.4g} not in [{lo}, {hi}]")
    return t


@dataclass(frozen=True, eq=False)  # array fields: compare by identity
class ReacherCondition:
    """Initial arm angles ``q0``, velocities ``qdot0`` and the target (world x, y), all checked.

    The elbow angle must lie in its joint range (±3 rad in v5).
    """

    q0: np.ndarray
    target: np.ndarray
    qdot0: np.ndarray = (0.0, 0.0)
    geometry: ReacherGeometry | None = None

    def __post_init__(self):
        g = reacher_geometry() if self.geometry is None else self.geometry
        q0 = _vector("q0", self.q0, 2)
        qd0 = _vector("qdot0", self.qdot0, 2)
        lo, hi = g.elbow_range
        if not lo <= q0[1] <= hi:
            raise UsageError(f"q0: the elbow angle {q0[1]:.4g} is outside its joint range [{lo}, {hi}]")
        object.__setattr__(self, "q0", q0)
        object.__setattr__(self, "qdot0", qd0)
        object.__setattr__(self, "target", check_target(self.target, g))
        object.__setattr__(self, "geometry", g)

    @property
    def x0(self) -> np.ndarray:
        """The initial state ``[q1, q2, q̇1, q̇2]``."""
        return np.concatenate([self.q0, self.qdot0])
