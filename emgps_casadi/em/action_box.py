"""Keep EM's planned mean actions inside the system's action bounds (SPEC §12 [departure, opt-in]).

Why. EM's controllers and models are linear-Gaussian and know no bounds, while the Reacher's
torques are clipped to ``[−1, 1]`` and EM's planned mean goes beyond them in the first steps. Fitted
on the planned actions, the model explains the clipped ones as process noise (0.2–0.3 (rad/s)²
per step on the joint velocities, against none in the simulator); feedback then looks worth its
noise, EM keeps late gains near the PD start's and its misses are the tested torque. Fitted on
the applied actions, the model holds inside the bounds but EM plans beyond them, and the step
guard undoes most steps (``docs/reacher_action_bounds.md`` measures the three).

What. After EM's step, the controller's mean is run through the fitted model's mean dynamics,
``x̄_{k+1} = A_k x̄_k + B_k ū_k + c_k`` (``x̃``'s mean is ``x``'s). Where a component of the mean action
``F_k x̄_k + e_k`` leaves the bounds, it is held at the bound: that row of ``F_k`` set to zero and
its ``e_k`` to the bound, the clamped dimensions' rule of box-constrained DDP (Tassa, Mansard and
Todorov 2014, which zeroes their feedback gains). ``Σ_k`` is kept.
"""

from __future__ import annotations

import numpy as np

from ..controllers import LinearGaussianController
from ..errors import UsageError


def clamp_to_action_bounds(controller: LinearGaussianController, model, low, high) -> tuple[LinearGaussianController, int]:
    """Return ``(controller, clamped)``: the controller whose mean action stays in ``[low, high]`` along the
    model's mean trajectory, and the number of (step, action component) pairs held at a bound.

    Parameters
    ----------
    controller : the controller to clamp (``u = F_k x̃ + e_k + N(0, Σ_k)``)
    model : the fitted dynamics (:class:`~emgps_casadi.inference.TVLGModel`: ``Ad``, ``Bd``, ``cd``, ``x1_mean``)
    low, high : [nu] the action bounds (``low < high``; infinite components are never reached)
    """
    K, nu, nx = controller.K, controller.nu, controller.nx
    if (model.Ad.shape[0], model.Ad.shape[1], model.Bd.shape[2]) != (K, nx, nu):
        raise UsageError(f"model: (K, nx, nu) = {(model.Ad.shape[0], model.Ad.shape[1], model.Bd.shape[2])} does not "
                         f"match the controller's {(K, nx, nu)}")
    low = np.broadcast_to(np.asarray(low, dtype=float), (nu,))
    high = np.broadcast_to(np.asarray(high, dtype=float), (nu,))
    if np.isnan(low).any() or np.isnan(high).any() or np.any(low >= high):
        raise UsageError(f"action bounds: need low < high in every component, got low={low.tolist()}, high={high.tolist()}")
    F, e = controller.F.copy(), controller.e.copy()
    x = np.asarray(model.x1_mean, dtype=float).reshape(nx)
    clamped = 0
    for k in range(K):
        u = F[k] @ x + e[k]
        out = (u < low) | (u > high)
        if out.any():
            u = np.clip(u, low, high)
            F[k, out] = 0.0
            e[k, out] = u[out]
            clamped += int(out.sum())
        x = model.Ad[k] @ x + model.Bd[k] @ u + model.cd[k]
    if not clamped:
        return controller, 0
    return controller.with_params(F=F, e=e), clamped
