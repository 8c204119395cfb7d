"""The global policy's covariance ``Σ^L_k`` from the local controllers' covariances (SPEC §9, eq. 22).

Minimising the KL ``D(Π ‖ π^c)`` over a covariance that is shared by the ``C`` conditions gives
``Σ^L_k = ((1/C) Σ_c (Σ̂^c_k)⁻¹)⁻¹``: the inverse of the averaged precisions. The paper prints
the KL with the signs of ``log|Σ^L|`` and ``tr(Σ̂⁻¹Σ^L)`` flipped, which would have no minimum;
the corrected KL (SPEC §9 [fill]) gives this closed form. Two diagonal
versions are offered:

- ``"paper"`` (default, eq. 22 of SPEC §9): ``Σ^L_k = ((1/C) Σ_c diag(Σ̂^c_k)⁻¹)⁻¹``, the
  inverse of the averaged *diagonal* precisions ``1 / Σ̂^c_{k,qq}``;
- ``"gps"``: GPS's rule ``Σ^L_{k,qq} = 1 / ((1/C) Σ_c (Σ̂^c_k)⁻¹)_{qq}``, the diagonal of the
  inverse of the averaged *full* precisions (cbfinn/gps ``policy_opt``, but per step).

The two agree when every ``Σ̂^c_k`` is diagonal. Since ``(Σ⁻¹)_qq ≥ 1 / Σ_qq`` for any SPD
``Σ``, the ``"gps"`` variances are never larger than the ``"paper"`` ones.
"""

from __future__ import annotations

import numpy as np

from ..errors import UsageError, finite_array

COVARIANCE_RULES = ("paper", "gps")


def check_rule(rule: str) -> str:
    """Return ``rule`` after checking it names a covariance rule."""
    if rule not in COVARIANCE_RULES:
        raise UsageError(f"covariance rule must be one of {COVARIANCE_RULES}, got {rule!r}")
    return rule


def _diagonal_precisions(precisions: np.ndarray, rule: str) -> np.ndarray:
    """Return the per-sample diagonal precisions ``[..., nu]`` that the rule averages."""
    if rule == "gps":
        return np.diagonal(precisions, axis1=-2, axis2=-1).copy()
    return 1.0 / np.diagonal(np.linalg.inv(precisions), axis1=-2, axis2=-1)


def policy_covariance(local_covariances: np.ndarray, rule: str = "paper") -> np.ndarray:
    """Return ``Σ^L_k`` (diagonal, shape [K, nu, nu]) from the local covariances of the ``C`` conditions.

    Parameters
    ----------
    local_covariances : array [C, K, nu, nu] (or [K, nu, nu] for ``C = 1``)
        ``Σ̂^{I,c}_k`` of the final local controllers, symmetric positive definite.
    rule : ``"paper"`` (eq. 22) or ``"gps"``; see the module docstring.
    """
    check_rule(rule)
    S = finite_array("local_covariances", local_covariances)
    if S.ndim == 3:
        S = S[None]
    if S.ndim != 4 or S.shape[-1] != S.shape[-2]:
        raise UsageError(f"local_covariances must have shape (C, K, nu, nu), got {np.shape(local_covariances)}")
    if np.linalg.eigvalsh(0.5 * (S + np.swapaxes(S, -1, -2))).min() <= 0:
        raise UsageError("local_covariances must be positive definite")
    d = _diagonal_precisions(np.linalg.inv(S), rule)  # [C, K, nu]
    var = 1.0 / d.mean(axis=0)
    return var[:, :, None] * np.eye(S.shape[-1])


def policy_variance_from_precisions(
    precisions: np.ndarray,
    step_index: np.ndarray,
    horizon: int,
    condition_index: np.ndarray | None = None,
    rule: str = "paper",
) -> tuple[np.ndarray, np.ndarray]:
    """Return the diagonal of ``Σ^L_k`` [K, nu] from per-sample precisions, and which steps had data [K].

    The diagonal precisions are averaged first over the samples of each (step, condition) — all
    samples of one condition share the controller's ``Σ̂^c_k`` — and then over the conditions
    present at that step, which is eq. 22's ``1/C`` average even when the conditions contribute
    different numbers of rollouts. Without ``condition_index`` all samples of a step form one group.
    Steps without samples get ``nan``.

    Parameters
    ----------
    precisions : array [N, nu, nu]  ``Σ̂_k⁻¹`` of the sample's local controller
    step_index : int array [N]  the step ``k`` of each sample, in ``[0, horizon)``
    horizon : int  ``K``
    condition_index : int array [N], optional
    rule : ``"paper"`` or ``"gps"``
    """
    check_rule(rule)
    d = _diagonal_precisions(np.asarray(precisions, dtype=float), rule)  # [N, nu]
    k = np.asarray(step_index, dtype=int)
    if condition_index is None:
        c = np.zeros_like(k)
    else:
        _, c = np.unique(np.asarray(condition_index), return_inverse=True)
    n_c = int(c.max()) + 1 if c.size else 1
    sums = np.zeros((horizon, n_c, d.shape[1]))
    counts = np.zeros((horizon, n_c))
    np.add.at(sums, (k, c), d)
    np.add.at(counts, (k, c), 1.0)
    present = counts > 0
    group_mean = np.where(present[..., None], sums / np.maximum(counts, 1)[..., None], 0.0)
    n_present = present.sum(axis=1)
    has = n_present > 0
    var = np.full((horizon, d.shape[1]), np.nan)
    var[has] = n_present[has, None] / group_mean[has].sum(axis=1)
    return var, has
