"""Supervised training pairs for the global policy from rollouts of the local controllers (SPEC §9)."""

from __future__ import annotations

from typing import Mapping, NamedTuple, Sequence

import numpy as np

from ..controllers import LinearGaussianController
from ..rollouts import Trajectories
from ..errors import UsageError


class PolicyTargets(NamedTuple):
    """Training pairs, one row per (rollout, step); the field order is :meth:`PolicyLearner.fit`'s.

    Attributes
    ----------
    states : [N·K, nx]   policy inputs ``x_k`` (the network appends ``k/K`` itself when it has ``step_input``)
    means : [N·K, nu]   target means ``μ_k = F_k x_k + e_k`` of the local controller
    precisions : [N·K, nu, nu]   ``Σ̂_k⁻¹`` of the local controller
    step_index : int [N·K]   ``k``
    condition_index : int [N·K]   the rollout's condition ``c``
    """

    states: np.ndarray
    means: np.ndarray
    precisions: np.ndarray
    step_index: np.ndarray
    condition_index: np.ndarray

    @staticmethod
    def concatenate(batches: Sequence["PolicyTargets"]) -> "PolicyTargets":
        """Stack several sets of pairs (e.g. several EM iterations) into one."""
        return PolicyTargets(*(np.concatenate([getattr(b, f) for b in batches]) for f in PolicyTargets._fields))


INPUTS = ("observations", "states")


def targets_from_controllers(
    trajectories: Trajectories,
    controllers: Sequence[LinearGaussianController] | Mapping[int, LinearGaussianController],
    inputs: str = "observations",
) -> PolicyTargets:
    """Return the pairs ``{x_k, μ_k = F^c_k x_k + e^c_k, Σ̂^{c⁻¹}_k}`` of every rollout and step (paper §4.3).

    By default ``x_k`` are the **measured** states ``x̃_k`` (``trajectories.observations``): the
    local controllers acted on ``x̃_k`` (SPEC §1: the controller's input is the measurement), so
    ``F_k x̃_k + e_k`` is the mean action they actually chose, and ``x̃_k`` is also what the global
    policy will see when it runs (SPEC §10). Training on the true states would teach a map from
    inputs the policy never receives. ``inputs="states"`` keeps the paper's literal ``x_k`` (true
    states, available in simulation only) for comparison.

    Parameters
    ----------
    trajectories : Trajectories
        ``N`` rollouts of horizon ``K``, each sampled with the controller of its ``condition``.
    controllers : sequence or mapping ``condition -> LinearGaussianController``
        The local controllers, horizon ``K``.
    inputs : ``"observations"`` (default) or ``"states"``
    """
    if inputs not in INPUTS:
        raise UsageError(f"inputs must be one of {INPUTS}, got {inputs!r}")
    K = trajectories.K
    X = (trajectories.observations if inputs == "observations" else trajectories.states)[:, :K]
    N, _, nx = X.shape
    nu = trajectories.nu
    means = np.empty((N, K, nu))
    precisions = np.empty((N, K, nu, nu))
    cache: dict[int, np.ndarray] = {}
    for n, c in enumerate(np.asarray(trajectories.condition, dtype=int)):
        try:
            ctrl = controllers[c]
        except (KeyError, IndexError):
            raise UsageError(f"controllers has no controller for condition {c}") from None
        if (ctrl.K, ctrl.nu, ctrl.nx) != (K, nu, nx):
            raise UsageError(
                f"controllers[{c}] has (K, nu, nx) = {(ctrl.K, ctrl.nu, ctrl.nx)}, trajectories have {(K, nu, nx)}"
            )
        means[n] = np.einsum("kux,kx->ku", ctrl.F, X[n]) + ctrl.e
        if c not in cache:
            P = np.linalg.inv(ctrl.cov)
            cache[c] = 0.5 * (P + np.swapaxes(P, -1, -2))
        precisions[n] = cache[c]
    steps = np.broadcast_to(np.arange(K), (N, K))
    conds = np.broadcast_to(np.asarray(trajectories.condition, dtype=int)[:, None], (N, K))
    return PolicyTargets(
        states=X.reshape(N * K, nx).copy(),
        means=means.reshape(N * K, nu),
        precisions=precisions.reshape(N * K, nu, nu),
        step_index=steps.reshape(-1).copy(),
        condition_index=conds.reshape(-1).copy(),
    )
