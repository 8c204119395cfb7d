"""What a global policy sees from one condition (SPEC §12): the type a task's ``policy_input`` returns.

A policy input maps measurements ``x̃ [..., nx]`` to the network's inputs ``[..., n_in]``. The
default for conditions with targets appends the target (:class:`AppendTarget`); a task may give
target-relative features instead (Reacher's fingertip relative to the target, as GPS's
end-effector points). :mod:`emgps_casadi.policy.conditioned` applies them to the training pairs and
the rollouts.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np

from ..errors import finite_array


class PolicyInput(Protocol):
    """What a policy sees from one condition: measurements ``[..., nx]`` to inputs ``[..., n_in]``."""

    def __call__(self, obs) -> np.ndarray: ...


class AppendTarget:
    """The policy input ``[x̃; t]``: the measurement with the condition's target (or any fixed vector) appended."""

    def __init__(self, target):
        self.target = finite_array("condition input", target).reshape(-1)

    def __call__(self, obs) -> np.ndarray:
        x = np.asarray(obs, dtype=float)
        return np.concatenate([x, np.broadcast_to(self.target, x.shape[:-1] + self.target.shape)], axis=-1)

    def __repr__(self) -> str:
        return f"AppendTarget({self.target.tolist()})"
