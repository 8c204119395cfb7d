"""The simulator's own derivatives: ``x_{k+1} ≈ A_k x_k + B_k u_k + c_k`` along a trajectory (SPEC §12).

Reacher-v5 integrates with RK4, which ``mujoco.mjd_transitionFD`` refuses, so each MuJoCo
substep is differenced here with centred differences of ``mj_step`` and the ``frame_skip``
substeps of one environment step (two in v5) are chained by the chain rule,

    A = A₂ A₁,   B = A₂ B₁ + B₂,   c = f(x̄, ū) − A x̄ − B ū,

so the model is exact at the nominal point. Control clamping is switched off in a private
copy of the model: a centred difference at the ±1 bound would otherwise see half the
torque and halve B. Actions beyond the bound are clipped first, as the environment does:
``B`` is then the derivative from inside the box, and ``c`` keeps the model exact at the
given nominal action.

Only the arm's state ``[qpos[:2], qvel[:2]]`` is differenced; the target's slide joints are
held at the target with zero velocity (they do not couple to the arm).
"""

from __future__ import annotations

import copy
import functools

import mujoco
import numpy as np

from ...errors import UsageError, check_positive, finite_array
from .condition import check_target
from .model import geometry_from_model, reacher_frame_skip, reacher_model

NX, NU = 4, 2


class SimulatorDerivatives:
    """Centred-difference Jacobians of Reacher-v5's step on a private, unclamped copy of its model.

    Parameters
    ----------
    model : the MjModel to difference (copied); gymnasium's Reacher-v5 model by default
    frame_skip : MuJoCo substeps per environment step; Reacher-v5's (2) by default
    eps : the relative difference step, scaled by ``max(1, |value|)`` per coordinate; the arm is
        nearly affine over such steps, so 1e-5 balances rounding against truncation (about 1e-10
        from differences of the environment step with 1e-4; 1e-6 gives about 1e-9)
    """

    def __init__(self, model: mujoco.MjModel | None = None, frame_skip: int | None = None, eps: float = 1e-5):
        base = reacher_model() if model is None else model
        self.model = copy.deepcopy(base)
        self.model.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_CLAMPCTRL)
        self.data = mujoco.MjData(self.model)
        self.geometry = geometry_from_model(self.model)
        self.frame_skip = reacher_frame_skip() if frame_skip is None else int(frame_skip)
        if self.frame_skip < 1:
            raise UsageError(f"frame_skip: must be at least 1, got {frame_skip!r}")
        check_positive("eps", eps)
        if eps >= 1e-2:
            raise UsageError(f"eps: must be in (0, 1e-2), got {eps!r}")
        self.eps = float(eps)
        self.ctrl_lo = self.model.actuator_ctrlrange[:, 0].copy()
        self.ctrl_hi = self.model.actuator_ctrlrange[:, 1].copy()
        self._target_qpos = np.zeros(2)

    def _substep(self, s: np.ndarray, u: np.ndarray) -> np.ndarray:
        """One MuJoCo step from arm state ``s`` under torque ``u`` (fresh solver state, target held)."""
        d = self.data
        d.time = 0.0
        d.qpos[:2], d.qpos[2:4] = s[:2], self._target_qpos
        d.qvel[:2], d.qvel[2:4] = s[2:], 0.0
        d.qacc_warmstart[:] = 0.0  # as after the environment's reset
        d.ctrl[:] = u
        mujoco.mj_step(self.model, d)
        return np.concatenate([d.qpos[:2], d.qvel[:2]])

    def _substep_jacobians(self, s: np.ndarray, u: np.ndarray):
        A, B = np.empty((NX, NX)), np.empty((NX, NU))
        for M, v, other, first in ((A, s, u, True), (B, u, s, False)):
            for i in range(v.size):
                h = self.eps * max(1.0, abs(v[i]))
                vp, vm = v.copy(), v.copy()
                vp[i] += h
                vm[i] -= h
                fp = self._substep(vp, other) if first else self._substep(other, vp)
                fm = self._substep(vm, other) if first else self._substep(other, vm)
                M[:, i] = (fp - fm) / (2.0 * h)
        return A, B

    def _set_target(self, target) -> None:
        self._target_qpos = self.geometry.target_qpos(check_target(target, self.geometry))

    def step(self, x, u, target) -> np.ndarray:
        """The environment step ``f(x, u)`` as the derivatives see it (``u`` clipped to the box)."""
        self._set_target(target)
        s = _vector("x", x, NX)
        u = np.clip(_vector("u", u, NU), self.ctrl_lo, self.ctrl_hi)
        for _ in range(self.frame_skip):
            s = self._substep(s, u)
        return s

    def linearize(self, states, actions, target):
        """Return ``(A [K, 4, 4], B [K, 4, 2], c [K, 4])`` of the environment step along ``(x̄, ū)``.

        ``states`` is ``[K+1, 4]`` (the last row is not used) or ``[K, 4]``; ``actions`` is ``[K, 2]``.
        """
        X = finite_array("states", states)
        U = finite_array("actions", actions)
        if U.ndim != 2 or U.shape[1] != NU or U.shape[0] < 1:
            raise UsageError(f"actions must have shape (K, {NU}), got {np.shape(actions)}")
        K = U.shape[0]
        if X.ndim != 2 or X.shape[1] != NX or X.shape[0] not in (K, K + 1):
            raise UsageError(f"states must have shape ({K + 1}, {NX}) or ({K}, {NX}) for {K} actions, "
                             f"got {np.shape(states)}")
        self._set_target(target)
        A, B, c = np.empty((K, NX, NX)), np.empty((K, NX, NU)), np.empty((K, NX))
        for k in range(K):
            s, u = X[k].copy(), np.clip(U[k], self.ctrl_lo, self.ctrl_hi)
            Ak, Bk = np.eye(NX), np.zeros((NX, NU))
            for _ in range(self.frame_skip):
                As, Bs = self._substep_jacobians(s, u)
                Ak, Bk = As @ Ak, As @ Bk + Bs
                s = self._substep(s, u)
            A[k], B[k] = Ak, Bk
            c[k] = s - Ak @ X[k] - Bk @ U[k]
        return A, B, c


def _vector(name: str, value, n: int) -> np.ndarray:
    return finite_array(name, value, shape=(n,)).copy()


@functools.lru_cache(maxsize=1)
def _default() -> SimulatorDerivatives:
    return SimulatorDerivatives()


def linearize_trajectory(states, actions, target):
    """``(A, B, c)`` of Reacher-v5's step along a mean trajectory (see :meth:`SimulatorDerivatives.linearize`)."""
    return _default().linearize(states, actions, target)
