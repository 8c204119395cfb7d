"""Numerical constants and helpers shared by every layer (NumPy and casadi alike)."""

from __future__ import annotations

import math

import numpy as np

LOG_2PI = math.log(2.0 * math.pi)
"""``log 2π``, the constant of every Gaussian log-density (SPEC §4, §5)."""


def symmetrise(M):
    """Return ``½ (M + Mᵀ)``: over the last two axes of a NumPy stack, or of one casadi matrix.

    Covariances built from products (``A P Aᵀ + Q``) drift from symmetry by rounding; the
    filters symmetrise after each update (SPEC §4, "numerically safe form").
    """
    if isinstance(M, np.ndarray):
        return 0.5 * (M + np.swapaxes(M, -1, -2))
    return 0.5 * (M + M.T)


def sample_gaussian(mean, cov, rng: np.random.Generator, size: int | None = None) -> np.ndarray:
    """Return draws of ``N(mean, cov)`` for a PSD, possibly singular ``cov`` (shape [nx] or [size, nx]).

    Sampled through the eigen-decomposition, not Cholesky, because task covariances are
    singular by design (zero initial velocity spread, SPEC §1).
    """
    mean = np.asarray(mean, dtype=float)
    w, V = np.linalg.eigh(symmetrise(np.asarray(cov, dtype=float)))
    shape = w.shape if size is None else (size,) + w.shape
    return mean + (rng.standard_normal(shape) * np.sqrt(np.clip(w, 0.0, None))) @ V.T


def floor_eigenvalues(M: np.ndarray, floor: float) -> np.ndarray:
    """Return the symmetric part of ``M`` with its eigenvalues raised to at least ``floor``.

    Parameters
    ----------
    M : array [..., n, n]
    floor : float

    Returns
    -------
    array [..., n, n], symmetric positive definite when ``floor > 0``
    """
    M = symmetrise(np.asarray(M, dtype=float))
    w, V = np.linalg.eigh(M)
    out = (V * np.maximum(w, floor)[..., None, :]) @ np.swapaxes(V, -1, -2)
    return symmetrise(out)
