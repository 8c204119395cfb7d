"""Packing of numeric arrays into the columns the symbolic graphs take as parameters.

casadi matrices are column-major, and sequences are laid out time-major: column ``k·N + n``
of a data matrix holds step ``k`` of sequence ``n``. Per-step parameters (a model, moments, an
LGSSM) are one column per step, their rows given by the ``*_layout`` functions.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from .kalman import Moments
from .lgssm import LGSSM, TVLGModel
from ..errors import UsageError


def _edges(sizes) -> tuple[list[slice], int]:
    """Return consecutive slices of the given sizes and their total."""
    edges = np.concatenate([[0], np.cumsum(sizes)]).astype(int).tolist()
    return [slice(a, b) for a, b in zip(edges[:-1], edges[1:])], edges[-1]


class ModelLayout(NamedTuple):
    """Rows of one step's model column (all matrices vectorised column-major)."""

    nx: int
    nu: int
    ny: int
    Ad: slice
    Bd: slice
    Ay: slice
    By: slice
    cd: slice
    cy: slice
    Sigma_P: slice
    measurement_variance: slice
    size: int


def model_layout(nx: int, nu: int, ny: int) -> ModelLayout:
    """Return the row slices of ``vec Ad, vec Bd, vec Ay, vec By, cd, cy, vec Σ^P, ϖ`` in a model column."""
    sl, size = _edges([nx * nx, nx * nu, ny * nx, ny * nu, nx, ny, (nx + ny) ** 2, nx])
    return ModelLayout(nx, nu, ny, *sl, size=size)


class MomentsLayout(NamedTuple):
    """Rows of one step's moments column (vectorised column-major)."""

    nx: int
    ny: int
    Phi: slice
    Psi: slice
    S: slice
    N: int
    size: int


def moments_layout(nx: int, ny: int) -> MomentsLayout:
    """Return the row slices of ``vec Φ_k, vec Ψ_k, vec S_k`` and the row of ``N`` in a moments column."""
    n, nz = nx + ny, nx + 1
    (Phi, Psi, S), size = _edges([n * n, n * nz, nz * nz])
    return MomentsLayout(nx, ny, Phi, Psi, S, size, size + 1)


class LGSSMLayout(NamedTuple):
    """Rows of one step's column of a packed :class:`LGSSM` (column-major vectors)."""

    nx: int
    ny: int
    nu: int
    A: slice
    B: slice
    b: slice
    C: slice
    D: slice
    d: slice
    Q: slice
    R: slice
    S: slice
    size: int


def lgssm_layout(nx: int, ny: int, nu: int = 0) -> LGSSMLayout:
    """Return the row slices of ``vec A, vec B, b, vec C, vec D, d, vec Q, vec R, vec S`` in an LGSSM column."""
    sl, size = _edges([nx * nx, nx * nu, nx, ny * nx, ny * nu, ny, nx * nx, ny * ny, nx * ny])
    return LGSSMLayout(nx, ny, nu, *sl, size=size)


def _vec(a: np.ndarray) -> np.ndarray:
    """Return ``vec`` of each matrix of a [K, r, c] stack, column-major, shape [K, r·c]."""
    return np.swapaxes(a, 1, 2).reshape(a.shape[0], -1)


def _columns(cols) -> np.ndarray:
    """Return per-step row blocks [K, ·] stacked as the parameter columns [rows, K]."""
    return np.ascontiguousarray(np.concatenate(cols, axis=1).T)


def pack_model(model: TVLGModel) -> np.ndarray:
    """Return the model's per-step parameter columns, shape [n_model, K] (see :func:`model_layout`)."""
    return _columns([
        _vec(model.Ad), _vec(model.Bd), _vec(model.Ay), _vec(model.By), model.cd, model.cy, _vec(model.Sigma_P),
        np.broadcast_to(model.measurement_variance, (model.K, model.nx)),
    ])


def pack_moments(moments: Moments) -> np.ndarray:
    """Return the moments' per-step columns ``(vec Φ_k, vec Ψ_k, vec S_k, N)``, shape [n_moments, K]."""
    K = moments.Phi.shape[0]
    if moments.Psi.shape[2] != moments.S.shape[1]:
        raise UsageError(f"moments.Psi {moments.Psi.shape} and moments.S {moments.S.shape} do not match")
    return _columns([_vec(moments.Phi), _vec(moments.Psi), _vec(moments.S), np.full((K, 1), float(moments.N))])


def pack_lgssm(lgssm: LGSSM) -> np.ndarray:
    """Return an LGSSM's per-step columns, shape [n_lgssm, K] (see :func:`lgssm_layout`)."""
    K, nx, ny = lgssm.K, lgssm.nx, lgssm.ny
    B = lgssm.B if lgssm.has_inputs else np.zeros((K, nx, 0))
    D = lgssm.D if lgssm.has_inputs else np.zeros((K, ny, 0))
    return _columns([
        _vec(lgssm.A), _vec(B), lgssm.b, _vec(lgssm.C), _vec(D), lgssm.d, _vec(lgssm.Q), _vec(lgssm.R), _vec(lgssm.S),
    ])


def pack_sequences(y) -> np.ndarray:
    """Return sequences ``y`` [K, n] or [N, K, n] (measurements, inputs) as the [n, K·N] matrix the graphs take."""
    y = np.asarray(y, dtype=float)
    Y = y[None] if y.ndim == 2 else y
    if Y.ndim != 3:
        raise UsageError(f"y must have shape (K, ny) or (N, K, ny), got {y.shape}")
    N, K, ny = Y.shape
    return np.ascontiguousarray(Y.transpose(2, 1, 0).reshape(ny, K * N))




def unpack_states(X: np.ndarray, N: int) -> np.ndarray:
    """Return a [nx, T·N] time-major matrix as an array [N, T, nx] (or [T, nx] if ``N == 1``)."""
    X = np.asarray(X)
    nx, TN = X.shape
    out = X.reshape(nx, TN // N, N).transpose(2, 1, 0)
    return out[0] if N == 1 else out


def unpack_covs(P: np.ndarray) -> np.ndarray:
    """Return a [nx, nx·T] horizontal stack of matrices as an array [T, nx, nx]."""
    P = np.asarray(P)
    nx = P.shape[0]
    return P.reshape(nx, -1, nx).transpose(1, 0, 2)
