"""Random, seeded test problems shared by the test modules (not a test module itself)."""

import numpy as np

from emgps_casadi.controllers import LinearGaussianController
from emgps_casadi.inference import LGSSM, TVLGModel


def rand_pd(rng, n, scale=1.0, floor=0.1):
    """A random symmetric positive-definite matrix with eigenvalues above ``floor``."""
    W = rng.standard_normal((n, n))
    return scale * W @ W.T / n + floor * np.eye(n)


def rand_lgssm(rng, K, nx, ny, nu=0, correlated=True):
    """Random time-varying LGSSM; the joint noise [[Q, S], [Sᵀ, R]] is a random PD matrix."""
    joint = np.stack([rand_pd(rng, nx + ny, 0.5, 0.05) for _ in range(K)])
    S = joint[:, :nx, nx:] if correlated else np.zeros((K, nx, ny))
    return LGSSM(
        A=np.eye(nx) + 0.3 * rng.standard_normal((K, nx, nx)),
        b=rng.standard_normal((K, nx)),
        C=rng.standard_normal((K, ny, nx)),
        d=rng.standard_normal((K, ny)),
        Q=joint[:, :nx, :nx], R=joint[:, nx:, nx:], S=S,
        B=rng.standard_normal((K, nx, nu)) if nu else None,
        D=rng.standard_normal((K, ny, nu)) if nu else None,
    )


def rand_model(rng, K, nx, nu, ny, noise=0.3, measurement_variance=None):
    """Random fitted-dynamics container (TVLGModel) with correlated joint noise.

    ``measurement_variance`` defaults to random per-state variances, so that every test also
    exercises a controller acting on measured states.
    """
    return TVLGModel(
        Ad=np.eye(nx) + 0.2 * rng.standard_normal((K, nx, nx)),
        Bd=0.5 * rng.standard_normal((K, nx, nu)),
        Ay=rng.standard_normal((K, ny, nx)),
        By=0.5 * rng.standard_normal((K, ny, nu)),
        cd=rng.standard_normal((K, nx)),
        cy=rng.standard_normal((K, ny)),
        Sigma_P=np.stack([rand_pd(rng, nx + ny, noise, 0.05) for _ in range(K)]),
        x1_mean=rng.standard_normal(nx),
        x1_cov=rand_pd(rng, nx, 0.5, 0.1),
        measurement_variance=0.2 * rng.random(nx) if measurement_variance is None else measurement_variance,
    )


def rand_controller(rng, K, nx, nu):
    """Random controller with a full upper-triangular Cholesky factor."""
    chol = np.triu(0.3 * rng.standard_normal((K, nu, nu)), 1)
    chol[:, np.arange(nu), np.arange(nu)] = 0.5 + rng.random((K, nu))
    return LinearGaussianController(F=0.3 * rng.standard_normal((K, nu, nx)), e=rng.standard_normal((K, nu)), chol=chol)
