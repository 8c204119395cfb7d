"""The global policy linearised around the local controller's states (MD-GPS's ``π̄``, SPEC §8).

Mirror-descent GPS constrains the C-step's KL against a linear-Gaussian stand-in for the neural
network: per step ``k``, the network's mean actions on the rollouts' states are regressed on
``[x; 1]``, with a weak Gaussian prior on the regression (GPS's constant policy prior: zero mean,
``Φ = ridge·I``) so that a step whose states barely vary still gives a well-posed fit. The
stand-in's covariance is the regression's residual covariance plus the network's own ``Σ^L_k``.
"""

from __future__ import annotations

import numpy as np

from ..controllers import LinearGaussianController
from ..numerics import symmetrise
from ..errors import UsageError


def linearize_policy(mean_fn, states: np.ndarray, policy_cov: np.ndarray, ridge: float = 1e-6) -> LinearGaussianController:
    """Return the linear-Gaussian controller ``N(F_k x + e_k, Σ̄_k)`` closest to ``mean_fn`` on ``states``.

    Parameters
    ----------
    mean_fn : ``x [n, nx] -> μ(x) [n, nu]`` (e.g. :meth:`GaussianMLPPolicy.mean`)
    states : [N, K, nx] the states the policy acts on at each step (N ≥ 2)
    policy_cov : [K, nu, nu] or [nu, nu] the policy's own covariance ``Σ^L_k``
    ridge : prior precision on the gains and offset, relative to the states' scale
    """
    X = np.asarray(states, float)
    if X.ndim != 3 or X.shape[0] < 2:
        raise UsageError(f"states must have shape (N >= 2, K, nx), got {X.shape}")
    if not np.all(np.isfinite(X)):
        raise UsageError("states contain NaN or infinite values")
    N, K, nx = X.shape
    mu = np.asarray(mean_fn(X.reshape(N * K, nx)), float).reshape(N, K, -1)
    nu = mu.shape[2]
    cov_pol = np.broadcast_to(np.asarray(policy_cov, float), (K, nu, nu))
    F, e, cov = np.empty((K, nu, nx)), np.empty((K, nu)), np.empty((K, nu, nu))
    for k in range(K):
        Z = np.hstack([X[:, k], np.ones((N, 1))])
        scale = max(float(np.mean(Z**2)), 1e-12)
        G = np.linalg.solve(Z.T @ Z + ridge * scale * N * np.eye(nx + 1), Z.T @ mu[:, k]).T  # [nu, nx+1]
        F[k], e[k] = G[:, :nx], G[:, nx]
        r = mu[:, k] - Z @ G.T
        cov[k] = symmetrise(r.T @ r / N + cov_pol[k])
    return LinearGaussianController.from_covariance(F, e, cov)
