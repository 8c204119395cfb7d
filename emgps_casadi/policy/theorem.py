"""Both sides of the paper's Theorem 1: the global policy is less noisy than the initial local ones (SPEC §9).

Paper Theorem 1 (§4.3): if ``Σ^L_k`` is given by eq. 22 (SPEC §9) from the final local covariances
``Σ̂^{I,c}_k``, and those come from the covariance update (SPEC §7, paper eqs. 17–18) started at ``Σ̂^{0,c}_k``,

``Σ_k tr((Σ^L_k)⁻¹)  ≥  (nu² K² / C) Σ_c (Σ_k tr Σ̂^{0,c}_k)⁻¹``.

The proof has two steps:

1. eq. 22 and the arithmetic-harmonic mean inequality over the ``nu·K`` diagonal entries of each
   condition: ``lhs ≥ (nu² K² / C) Σ_c (Σ_k tr Σ̂^{I,c}_k)⁻¹`` (:attr:`Theorem1Bound.middle`);
   this holds for *any* SPD local covariances (and for the ``"gps"`` rule too, whose precisions
   are larger);
2. SOC-EM Theorem VI.4: ``Σ_k tr Σ̂^{I,c}_k ≤ Σ_k tr Σ̂^{0,c}_k`` for every ``c``
   (:attr:`Theorem1Bound.trace_decreased`), which turns the middle term into the right-hand side.

So the bound holds whenever the traces decreased; it is not a property of arbitrary covariances
(if they grew, e.g. ``Σ̂^I = 4 Σ̂^0``, it fails). The left-hand side must be read as
``Σ_k tr((Σ^L_k)⁻¹)``, as the proof does: the other reading ``Σ_k (tr Σ^L_k)⁻¹`` is false for
``nu > 1`` even when nothing changes (``Σ̂^0 = Σ̂^I = I``, ``nu = 2``: ``K/2 < 2K``).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from .covariance import policy_covariance
from ..errors import UsageError, finite_array


class Theorem1Bound(NamedTuple):
    """Both sides of Theorem 1 and the proof's intermediate quantities."""

    lhs: float
    """``Σ_k tr((Σ^L_k)⁻¹)``."""
    rhs: float
    """``(nu² K² / C) Σ_c (Σ_k tr Σ̂^{0,c}_k)⁻¹``."""
    middle: float | None
    """``(nu² K² / C) Σ_c (Σ_k tr Σ̂^{I,c}_k)⁻¹`` (needs the final local covariances)."""
    trace_initial: np.ndarray
    """``Σ_k tr Σ̂^{0,c}_k`` per condition, shape [C]."""
    trace_final: np.ndarray | None
    """``Σ_k tr Σ̂^{I,c}_k`` per condition, shape [C] (needs the final local covariances)."""
    trace_decreased: bool | None
    """The hypothesis supplied by SOC-EM Theorem VI.4: ``trace_final ≤ trace_initial`` for every ``c``."""

    @property
    def holds(self) -> bool:
        """Return whether ``lhs ≥ rhs`` (up to a relative rounding tolerance of 1e-12)."""
        return bool(self.lhs >= self.rhs * (1 - 1e-12))


def _covariances(name: str, value, ndim: int) -> np.ndarray:
    S = finite_array(name, value)
    if S.ndim == ndim - 1 and ndim == 4:
        S = S[None]
    if S.ndim != ndim or S.shape[-1] != S.shape[-2]:
        raise UsageError(f"{name} must have {ndim} dimensions ending in (nu, nu), got shape {np.shape(value)}")
    if not np.allclose(S, np.swapaxes(S, -1, -2), rtol=1e-10, atol=1e-12):
        raise UsageError(f"{name} must be symmetric")
    if np.linalg.eigvalsh(S).min() <= 0:
        raise UsageError(f"{name} must be positive definite")
    return S


def theorem1_bound(
    global_covariances: np.ndarray | None,
    initial_covariances: np.ndarray,
    final_covariances: np.ndarray | None = None,
    rule: str = "paper",
) -> Theorem1Bound:
    """Return both sides of paper Theorem 1 (check ``result.lhs >= result.rhs`` or ``result.holds``).

    Parameters
    ----------
    global_covariances : array [K, nu, nu] or None
        ``Σ^L_k`` of the global policy (e.g. ``policy.cov``). ``None`` computes it by eq. 22
        (``rule``) from ``final_covariances``.
    initial_covariances : array [C, K, nu, nu]
        ``Σ̂^{0,c}_k``, the local covariances the EM iterations started from.
    final_covariances : array [C, K, nu, nu], optional
        ``Σ̂^{I,c}_k``, the final local covariances; needed for the proof's middle term and to
        check its hypothesis (the traces decreased).
    rule : ``"paper"`` or ``"gps"``, used only when ``global_covariances`` is ``None``.
    """
    S0 = _covariances("initial_covariances", initial_covariances, 4)
    C, K, nu, _ = S0.shape
    SI = None if final_covariances is None else _covariances("final_covariances", final_covariances, 4)
    if SI is not None and SI.shape != S0.shape:
        raise UsageError(f"final_covariances must have shape {S0.shape} like initial_covariances, got {SI.shape}")
    if global_covariances is None:
        if SI is None:
            raise UsageError("global_covariances is None: pass final_covariances to compute it by eq. 22")
        SL = policy_covariance(SI, rule)
    else:
        SL = _covariances("global_covariances", global_covariances, 3)
        if SL.shape != (K, nu, nu):
            raise UsageError(f"global_covariances must have shape {(K, nu, nu)}, got {SL.shape}")
    lhs = float(np.trace(np.linalg.inv(SL), axis1=1, axis2=2).sum())
    scale = nu**2 * K**2 / C
    tr0 = np.trace(S0, axis1=2, axis2=3).sum(axis=1)
    rhs = float(scale * np.sum(1.0 / tr0))
    if SI is None:
        return Theorem1Bound(lhs, rhs, None, tr0, None, None)
    trI = np.trace(SI, axis1=2, axis2=3).sum(axis=1)
    middle = float(scale * np.sum(1.0 / trI))
    return Theorem1Bound(lhs, rhs, middle, tr0, trI, bool(np.all(trI <= tr0 * (1 + 1e-12))))
