"""Normal-inverse-Wishart posterior of the tuple Gaussian and its conditioning (SPEC §2.2–2.3).

Pure functions over time-major arrays; every function accepts a leading batch (time) axis.
"""

from __future__ import annotations

import numpy as np
from scipy import linalg as sla

from ..numerics import symmetrise
from ..errors import UsageError


def empirical_moments(samples: np.ndarray, extra_cov: np.ndarray | None = None):
    """Return the empirical mean and *biased* covariance of samples, per step.

    Parameters
    ----------
    samples : array [M, K, D]
        ``M`` samples at each of ``K`` steps.
    extra_cov : array [K, D, D], optional
        Added to the covariance: the mean posterior covariance of latent entries when the
        samples are smoothed means (``E[t tᵀ] = E[t] E[t]ᵀ + Cov(t | data)``, SPEC §2.5).

    Returns
    -------
    mean : array [K, D]
    cov : array [K, D, D]
    """
    samples = np.asarray(samples, dtype=float)
    mean = samples.mean(axis=0)
    d = samples - mean
    cov = np.einsum("mki,mkj->kij", d, d) / samples.shape[0]
    if extra_cov is not None:
        cov = cov + extra_cov
    return mean, symmetrise(cov)


def niw_posterior(mean_hat, cov_hat, n, prior_mean, prior_cov, k0: float, n0: float):
    """Return the NIW posterior mean and covariance of the tuple Gaussian (SPEC §2.2).

    ``ω = (k0·ω0 + M·ω̂)/(k0 + M)``,
    ``Λ = (Φ + M·Λ̂ + (k0·M/(k0+M))(ω̂ - ω0)(ω̂ - ω0)ᵀ)/(M + n0)`` with ``Φ = k0·Λ0``
    (GPS's ``gauss_fit_joint_prior``, with its ``m`` as ``k0``).

    Parameters
    ----------
    mean_hat : array [..., D]
        Empirical mean ``ω̂``.
    cov_hat : array [..., D, D]
        Biased empirical covariance ``Λ̂``.
    n : float
        Number of samples ``M``.
    prior_mean : array [..., D]
        ``ω0``.
    prior_cov : array [..., D, D]
        ``Λ0``.
    k0, n0 : float
        Prior strengths (pseudo-samples for the mean and for the covariance).

    Returns
    -------
    mean : array [..., D]
    cov : array [..., D, D], symmetric
    """
    mean_hat = np.asarray(mean_hat, dtype=float)
    prior_mean = np.asarray(prior_mean, dtype=float)
    if n + n0 <= 0:
        raise UsageError("the NIW posterior needs M + n0 > 0 (no data and no prior)")
    mean = (k0 * prior_mean + n * mean_hat) / (k0 + n) if k0 + n > 0 else mean_hat
    d = mean_hat - prior_mean
    shift = (k0 * n / (k0 + n)) if k0 + n > 0 else 0.0
    cov = (k0 * np.asarray(prior_cov) + n * np.asarray(cov_hat) + shift * d[..., :, None] * d[..., None, :]) / (n + n0)
    return mean, symmetrise(cov)


def condition_gaussian(mean, cov, nz: int, regularization: float = 0.0, events: list | None = None):
    """Return the linear-Gaussian conditional of ``ζ`` given ``z`` for ``[z; ζ] ~ N(mean, cov)``.

    ``A = Λ_ζz Λ_zz⁻¹``, ``c = ω_ζ - A ω_z``, ``Σ = Λ_ζζ - Λ_ζz Λ_zz⁻¹ Λ_zζ`` (SPEC §2.3), with
    ``regularization·I`` added to ``Λ_zz`` first (SPEC §2.2) so constant inputs stay solvable.

    Parameters
    ----------
    mean : array [..., D]
    cov : array [..., D, D]
    nz : int
        Dimension of the conditioning block ``z`` (the leading entries).
    regularization : float
    events : list, optional
        Receives one sentence naming the batch entries (time steps) whose ``Λ_zz`` was
        singular (numerical rank below ``nz``) and fell back to the pseudo-inverse, so a fit
        report can show it.

    Returns
    -------
    A : array [..., D-nz, nz]
    c : array [..., D-nz]
    Sigma : array [..., D-nz, D-nz], symmetric (PSD up to rounding)
    """
    mean = np.asarray(mean, dtype=float)
    cov = symmetrise(np.asarray(cov, dtype=float))
    batch = cov.shape[:-2]
    D = cov.shape[-1]
    covs = cov.reshape((-1, D, D))
    means = mean.reshape((-1, D))
    A = np.empty((covs.shape[0], D - nz, nz))
    singular = []
    for i, L in enumerate(covs):
        Lzz = L[:nz, :nz] + regularization * np.eye(nz)
        # Singular means numerical rank below nz (numpy.linalg.matrix_rank's tolerance), not
        # a Cholesky failure: whether a zero pivot rounds to ±tiny depends on the BLAS kernel.
        w, V = np.linalg.eigh(Lzz)
        tol = nz * np.finfo(float).eps * np.abs(w).max()
        if w[0] > tol:
            A[i] = sla.cho_solve(sla.cho_factor(Lzz, lower=True, check_finite=False), L[:nz, nz:], check_finite=False).T
        else:
            # A singular [x, u] block without regularisation: the minimum-norm regression.
            keep = np.abs(w) > tol  # as scipy's pinvh
            A[i] = ((V[:, keep] / w[keep]) @ (V[:, keep].T @ L[:nz, nz:])).T
            singular.append(i)
    if singular and events is not None:
        where = "" if batch == () else f" at entries {singular} of {covs.shape[0]}"
        events.append(f"conditioning: the [x, u] covariance is singular{where}; "
                      "used the pseudo-inverse (minimum-norm regression)")
    Lzz = covs[:, :nz, :nz] + regularization * np.eye(nz)
    Sigma = covs[:, nz:, nz:] - A @ Lzz @ np.swapaxes(A, 1, 2)
    c = means[:, nz:] - np.einsum("bij,bj->bi", A, means[:, :nz])
    return (
        A.reshape(batch + (D - nz, nz)),
        c.reshape(batch + (D - nz,)),
        symmetrise(Sigma).reshape(batch + (D - nz, D - nz)),
    )


def joint_from_conditional(mean_z, cov_zz, A, c, Sigma):
    """Return the joint Gaussian of ``[z; ζ]`` for ``z ~ N(ω_z, Λ_zz)``, ``ζ | z ~ N(A z + c, Σ)``.

    The inverse of :func:`condition_gaussian`: ``ω = [ω_z; A ω_z + c]``,
    ``Λ = [[Λ_zz, Λ_zz Aᵀ], [A Λ_zz, A Λ_zz Aᵀ + Σ]]``. Used to turn the pooled identified
    model into a per-step NIW prior (SPEC §2.5).

    Parameters
    ----------
    mean_z : array [..., nz]
    cov_zz : array [..., nz, nz]
    A : array [..., nζ, nz]
    c : array [..., nζ]
    Sigma : array [..., nζ, nζ]

    Returns
    -------
    mean : array [..., nz+nζ]
    cov : array [..., nz+nζ, nz+nζ]
    """
    mean_z, cov_zz, A, c, Sigma = (np.asarray(a, dtype=float) for a in (mean_z, cov_zz, A, c, Sigma))
    nz, nzeta = mean_z.shape[-1], c.shape[-1]
    batch = np.broadcast_shapes(mean_z.shape[:-1], cov_zz.shape[:-2], A.shape[:-2], c.shape[:-1], Sigma.shape[:-2])
    mean_z = np.broadcast_to(mean_z, batch + (nz,))
    cov_zz = np.broadcast_to(cov_zz, batch + (nz, nz))
    A = np.broadcast_to(A, batch + (nzeta, nz))
    Czetaz = A @ cov_zz
    mean = np.concatenate([mean_z, np.einsum("...ij,...j->...i", A, mean_z) + c], axis=-1)
    top = np.concatenate([cov_zz, np.swapaxes(Czetaz, -1, -2)], axis=-1)
    bottom = np.concatenate([Czetaz, Czetaz @ np.swapaxes(A, -1, -2) + Sigma], axis=-1)
    return mean, symmetrise(np.concatenate([top, bottom], axis=-2))
