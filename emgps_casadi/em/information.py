"""The information matrix and the covariance update of paper eqs. 17–18 (SPEC §7).

``𝓘(θ^i, θ^{i+1}) = I - (-∇²𝓛|θ^{i+1})⁻¹ (-∇²L_θ(Y)|θ^i)`` is the Jacobian of the EM map (the
fraction of missing information). Its principal block ``𝓘_Σ`` on ``σ = col_k vech U_k``
updates ``σ^{i+1} = 𝓘_Σ σ^i``. Away from the optimum its eigenvalues leave ``[0, 1]`` (a
prototype found [-52, 28]), so the raw update diverges; the safeguards of SPEC §7 are applied
here (symmetrised, eigenvalues clipped to ``[0, 1]``) and in the optimizer (accepted only if
the likelihood does not fall).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from ..numerics import symmetrise
from ..errors import UsageError


class InformationUpdate(NamedTuple):
    """The covariance block of the information matrix and the update it gives."""

    I_sigma: np.ndarray
    """[s, s] the raw principal block ``𝓘_Σ``."""
    raw_eigenvalues: np.ndarray
    """Eigenvalues of the raw block (real parts; it is not symmetric)."""
    clipped: np.ndarray
    """[s, s] the symmetrised block with eigenvalues clipped to [0, 1] (so ‖·‖₂ ≤ 1)."""
    sigma: np.ndarray
    """[s] the updated ``σ^{i+1} = clipped · σ^i``."""
    singular_directions: int = 0
    """Directions in which ``∇²𝓛`` carries no information (e.g. a state with zero variance at a
    step, such as the velocity at ``k = 1`` when ``P_1 = diag(0.1, 0.1, 0, 0)``); solved by
    pseudo-inverse, so those parameters get no update."""


def information_sigma_block(aux_hessian: np.ndarray, obs_hessian_cols: np.ndarray, sigma_index: np.ndarray) -> np.ndarray:
    """Return ``𝓘_Σ = I - [(-∇²𝓛)⁻¹ (-∇²L)]_{ΣΣ}``.

    Parameters
    ----------
    aux_hessian : [n, n] ``∇²_θ 𝓛(θ, θ^i)`` at ``θ^{i+1}`` (negative definite at a maximum)
    obs_hessian_cols : [n, s] the columns ``sigma_index`` of ``∇²_θ L_θ(Y)`` at ``θ^i``
    sigma_index : [s] positions of ``σ`` in ``θ``
    """
    return _sigma_block(aux_hessian, obs_hessian_cols, sigma_index)[0]


def _sigma_block(aux_hessian, obs_hessian_cols, sigma_index, rel_tol: float = 1e-12):
    n = aux_hessian.shape[0]
    if aux_hessian.shape != (n, n) or obs_hessian_cols.shape != (n, sigma_index.size):
        raise UsageError(
            f"need aux_hessian [n, n] and obs_hessian_cols [n, s]; got {aux_hessian.shape} and {obs_hessian_cols.shape}"
        )
    # (A⁻¹ B)[Σ, Σ] = (A⁻¹ B[:, Σ])[Σ, :]: only the covariance columns of B are needed. A is
    # symmetric and may be singular (no information in some direction): a pseudo-inverse by eigh.
    w, V = np.linalg.eigh(-symmetrise(aux_hessian))
    keep = np.abs(w) > rel_tol * max(np.abs(w).max(), 1e-300)
    X = (V[:, keep] / w[keep]) @ (V[:, keep].T @ -obs_hessian_cols)
    return np.eye(sigma_index.size) - X[sigma_index, :], int((~keep).sum())


def clip_unit_interval(M: np.ndarray) -> np.ndarray:
    """Return the symmetric part of ``M`` with its eigenvalues clipped to ``[0, 1]``."""
    w, V = np.linalg.eigh(symmetrise(M))
    return (V * np.clip(w, 0.0, 1.0)) @ V.T


def information_update(aux_hessian, obs_hessian_cols, sigma_index, sigma_prev) -> InformationUpdate:
    """Return the safeguarded update ``σ^{i+1} = clip(sym 𝓘_Σ) σ^i`` (SPEC §7)."""
    I_sigma, singular = _sigma_block(aux_hessian, obs_hessian_cols, sigma_index)
    clipped = clip_unit_interval(I_sigma)
    return InformationUpdate(
        I_sigma=I_sigma,
        raw_eigenvalues=np.sort(np.linalg.eigvals(I_sigma).real),
        clipped=clipped,
        sigma=clipped @ np.asarray(sigma_prev, dtype=float),
        singular_directions=singular,
    )
