"""The exact linear point mass as a fitted-model stand-in (SPEC §1, §7b).

EM on this model, with no refit, is the test of SPEC §7b: it must reach the exact-model optimum
of :mod:`emgps_casadi.evaluation.yardsticks`.
"""

from __future__ import annotations

import numpy as np

from ..config import Task
from ..tasks import exact_linear_model
from ..inference import TVLGModel
from ..evaluation.yardsticks import initial_state_moments, measurement_variances


def exact_model(task: Task, condition: int = 0, process_noise: float = 1e-6) -> TVLGModel:
    """Return the exact linear point mass of ``task`` as a :class:`TVLGModel` (SPEC §1).

    The point mass has no process noise, but the M-step's complete-data likelihood needs a
    non-singular ``Π_k`` (velocity actuation drives position and velocity with one input, so
    ``B Σ Bᵀ`` has rank 2 of 4): ``process_noise·I`` (default 1e-6, which moves the oracle's
    expected cost by less than 1e-4) keeps it so. The output row is a placeholder cost channel (zero, unit variance) that the
    ``quadratic`` observation mode replaces; ``measurement_variance`` is the task's ϖ. EM on this
    model (no refit) is the test of SPEC §7b: it must reach :func:`exact_model_optimum`.
    """
    A, B, c = exact_linear_model(task)
    K, nx, nu = task.horizon, A.shape[0], B.shape[1]
    Sigma_P = np.zeros((K, nx + 1, nx + 1))
    Sigma_P[:, :nx, :nx] = process_noise * np.eye(nx)
    Sigma_P[:, nx, nx] = 1.0
    m1, P1 = initial_state_moments(task, condition)
    return TVLGModel(
        Ad=np.broadcast_to(A, (K, nx, nx)), Bd=np.broadcast_to(B, (K, nx, nu)),
        Ay=np.zeros((K, 1, nx)), By=np.zeros((K, 1, nu)), cd=np.broadcast_to(c, (K, nx)), cy=np.zeros((K, 1)),
        Sigma_P=Sigma_P, x1_mean=m1, x1_cov=P1, measurement_variance=measurement_variances(task, nx),
    )
