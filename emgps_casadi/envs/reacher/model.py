"""Geometry and forward kinematics of MuJoCo's Reacher-v5, read from its own model (SPEC §12).

The arm is planar: ``body0`` (the shoulder, joint0 about z) carries ``body1`` (the elbow,
joint1 about z), which carries the ``fingertip`` body. With the bodies' frames unrotated, the
fingertip in the world plane is

    p(q) = b + R(q1) r1 + R(q1 + q2) r2,

``b`` the shoulder's position, ``r1`` the elbow's offset in body0, ``r2`` the fingertip's offset
in body1 (the model has no sites; these offsets are the link lengths). The target's slide
joints move the ``target`` body by ``qpos[2:4] - qpos0[2:4]`` from its model position.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import casadi as ca
import gymnasium as gym
import mujoco
import numpy as np

from ...errors import UsageError, finite_array

ENV_ID = "Reacher-v5"
ARM_BODIES = ("body0", "body1", "fingertip")
ARM_JOINTS = ("joint0", "joint1")
TARGET_BODY = "target"
TARGET_JOINTS = ("target_x", "target_y")


@dataclass(frozen=True)
class ReacherGeometry:
    """The planar arm and the target's slide box, in world coordinates (metres, radians).

    ``base``, ``r1``, ``r2`` are 2-vectors (tuples, so the geometry can key a cache).
    ``elbow_range`` bounds q2; ``shoulder_range`` is ``None`` (joint0 is unlimited).
    ``target_origin`` is the target body's world position at ``target_qpos0``, and
    ``target_range`` bounds each slide joint's qpos.
    """

    base: tuple[float, float]
    r1: tuple[float, float]
    r2: tuple[float, float]
    elbow_range: tuple[float, float]
    shoulder_range: tuple[float, float] | None
    target_origin: tuple[float, float]
    target_qpos0: tuple[float, float]
    target_range: tuple[tuple[float, float], tuple[float, float]]
    height: float

    @property
    def l1(self) -> float:
        return float(np.hypot(*self.r1))

    @property
    def l2(self) -> float:
        return float(np.hypot(*self.r2))

    @property
    def reach(self) -> float:
        """The largest fingertip distance from the base (arm straight)."""
        return self.l1 + self.l2

    @property
    def inner_reach(self) -> float:
        """The smallest fingertip distance from the base the elbow limit allows."""
        bend = max(abs(a) for a in self.elbow_range)
        bend = min(bend, np.pi)
        # law of cosines with the elbow bent as far as its range lets it
        r1, r2 = np.asarray(self.r1), np.asarray(self.r2)
        return float(np.hypot(*(r1 + _rot(bend) @ r2)))

    def target_qpos(self, target) -> np.ndarray:
        """The slide joints' qpos that put the target body at the world point ``target``."""
        t = np.asarray(target, dtype=float)
        # the offset first: it is exactly 0 in v5 (ref = body position), so qpos = target exactly
        return t + (np.asarray(self.target_qpos0) - np.asarray(self.target_origin))


def _rot(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s], [s, c]])


def _id(model, kind, name: str) -> int:
    i = mujoco.mj_name2id(model, kind, name)
    if i < 0:
        raise ValueError(f"the Reacher model has no {kind.name[6:].lower()} named {name!r}")
    return i


def geometry_from_model(model: mujoco.MjModel) -> ReacherGeometry:
    """Read the arm's geometry from a Reacher MjModel; refuse a model the planar formula misfits."""
    B, J = mujoco.mjtObj.mjOBJ_BODY, mujoco.mjtObj.mjOBJ_JOINT
    b0, b1, tip = (_id(model, B, n) for n in ARM_BODIES)
    tgt = _id(model, B, TARGET_BODY)
    j0, j1 = (_id(model, J, n) for n in ARM_JOINTS)
    tx, ty = (_id(model, J, n) for n in TARGET_JOINTS)
    # the closed form holds for unrotated body frames, z hinges at the body origins, zero refs
    for b in (b0, b1, tip):
        if not np.allclose(model.body_quat[b], [1, 0, 0, 0]):
            raise ValueError(f"body {b} of the Reacher model is rotated; the planar kinematics assume it is not")
    for j, body in ((j0, b0), (j1, b1)):
        ok = (model.jnt_bodyid[j] == body and model.jnt_type[j] == mujoco.mjtJoint.mjJNT_HINGE
              and np.allclose(model.jnt_axis[j], [0, 0, 1]) and np.allclose(model.jnt_pos[j], 0)
              and model.qpos0[model.jnt_qposadr[j]] == 0)
        if not ok:
            raise ValueError(f"joint {j} of the Reacher model is not a z hinge at its body's origin with ref 0")
    if list(model.jnt_qposadr[[j0, j1, tx, ty]]) != [0, 1, 2, 3]:
        raise ValueError("the Reacher model's qpos is not [joint0, joint1, target_x, target_y]")
    if not (np.allclose(model.jnt_axis[tx], [1, 0, 0]) and np.allclose(model.jnt_axis[ty], [0, 1, 0])):
        raise ValueError("the Reacher model's target joints do not slide along x and y")

    def rng(j):
        return (float(model.jnt_range[j, 0]), float(model.jnt_range[j, 1])) if model.jnt_limited[j] else None

    if rng(j1) is None or rng(tx) is None or rng(ty) is None:
        raise ValueError("the Reacher model's elbow and target joints must be limited")
    pos = model.body_pos
    return ReacherGeometry(
        base=(float(pos[b0, 0]), float(pos[b0, 1])),
        r1=(float(pos[b1, 0]), float(pos[b1, 1])),
        r2=(float(pos[tip, 0]), float(pos[tip, 1])),
        elbow_range=rng(j1),
        shoulder_range=rng(j0),
        target_origin=(float(pos[tgt, 0]), float(pos[tgt, 1])),
        target_qpos0=(float(model.qpos0[2]), float(model.qpos0[3])),
        target_range=(rng(tx), rng(ty)),
        height=float(pos[b0, 2]),
    )


@functools.lru_cache(maxsize=1)
def _reacher_sim():
    env = gym.make(ENV_ID).unwrapped
    env.close()
    return env


def reacher_model() -> mujoco.MjModel:
    """The MjModel gymnasium's ``Reacher-v5`` builds (loaded once; treat it as read-only)."""
    return _reacher_sim().model


def reacher_frame_skip() -> int:
    """MuJoCo steps per environment step in ``Reacher-v5`` (2 of 0.01 s: ``dt = 0.02``)."""
    return int(_reacher_sim().frame_skip)


@functools.lru_cache(maxsize=1)
def reacher_geometry() -> ReacherGeometry:
    """The geometry of gymnasium's ``Reacher-v5`` (link lengths 0.1 and 0.11 m in v5)."""
    return geometry_from_model(reacher_model())


def _angles(x) -> np.ndarray:
    x = finite_array("fingertip(x)", x)
    if x.ndim == 0 or x.shape[-1] not in (2, 4):
        raise UsageError(f"fingertip: expected joint angles [..., 2] or states [..., 4], got shape {x.shape}")
    return x[..., :2]


def fingertip(x, geometry: ReacherGeometry | None = None) -> np.ndarray:
    """Return the fingertip's world ``(x, y)`` for angles ``[..., 2]`` or states ``[..., 4]``."""
    g = reacher_geometry() if geometry is None else geometry
    q = _angles(x)
    a1, a12 = q[..., 0], q[..., 0] + q[..., 1]
    (r1x, r1y), (r2x, r2y) = g.r1, g.r2
    px = g.base[0] + np.cos(a1) * r1x - np.sin(a1) * r1y + np.cos(a12) * r2x - np.sin(a12) * r2y
    py = g.base[1] + np.sin(a1) * r1x + np.cos(a1) * r1y + np.sin(a12) * r2x + np.cos(a12) * r2y
    return np.stack([px, py], axis=-1)


def fingertip_velocity(x, geometry: ReacherGeometry | None = None) -> np.ndarray:
    """Return the fingertip's world velocity ``ṗ = J(q) q̇`` for states ``x = [..., q1, q2, q̇1, q̇2]``.

    With ``R'(a) r = R(a + π/2) r``: ``ṗ = R'(q1) r1 q̇1 + R'(q1 + q2) r2 (q̇1 + q̇2)``.
    """
    g = reacher_geometry() if geometry is None else geometry
    x = finite_array("fingertip_velocity(x)", x)
    if x.ndim == 0 or x.shape[-1] != 4:
        raise UsageError(f"fingertip_velocity: expected states [..., 4], got shape {x.shape}")
    a1, a12 = x[..., 0], x[..., 0] + x[..., 1]
    w1, w12 = x[..., 2], x[..., 2] + x[..., 3]
    (r1x, r1y), (r2x, r2y) = g.r1, g.r2
    vx = -(np.sin(a1) * r1x + np.cos(a1) * r1y) * w1 - (np.sin(a12) * r2x + np.cos(a12) * r2y) * w12
    vy = (np.cos(a1) * r1x - np.sin(a1) * r1y) * w1 + (np.cos(a12) * r2x - np.sin(a12) * r2y) * w12
    return np.stack([vx, vy], axis=-1)


def fingertip_expr(x, geometry: ReacherGeometry):
    """The fingertip as a CasADi expression of a state (or angle) vector ``x``."""
    a1, a12 = x[0], x[0] + x[1]
    (r1x, r1y), (r2x, r2y) = geometry.r1, geometry.r2
    px = geometry.base[0] + ca.cos(a1) * r1x - ca.sin(a1) * r1y + ca.cos(a12) * r2x - ca.sin(a12) * r2y
    py = geometry.base[1] + ca.sin(a1) * r1x + ca.cos(a1) * r1y + ca.sin(a12) * r2x + ca.cos(a12) * r2y
    return ca.vertcat(px, py)


@functools.lru_cache(maxsize=16)
def _fingertip_function(geometry: ReacherGeometry) -> ca.Function:
    x = ca.SX.sym("x", 4)
    return ca.Function("fingertip", [x], [fingertip_expr(x, geometry)], ["x"], ["p"])


def fingertip_function(geometry: ReacherGeometry | None = None) -> ca.Function:
    """``p = fingertip(x)`` as a CasADi Function of the state ``x = [q1, q2, q̇1, q̇2]`` (built once)."""
    return _fingertip_function(reacher_geometry() if geometry is None else geometry)
