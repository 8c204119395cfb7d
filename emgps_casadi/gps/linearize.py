"""The global policy linearised around the local controller's states (MD-GPS's ``π̄``, SPEC §8).

Mirror-descent GPS constrains the C-step's KL against a linear-Gaussian stand-in for the neural
network. As GPS's constant policy prior (``policy_prior.py``, ``gauss_fit_joint_prior``), per
step ``k`` a Gaussian is fitted to the joint samples ``[x; μ(x)]`` of the ``N`` rollouts, each
weighted ``1/N``, with a normal-inverse-Wishart prior of mean ``0``, scale
``Φ = s·blockdiag(I_nx, 1e-5·I_nu)``, ``m = 0`` and ``n0 = s`` (``s`` the prior strength):

    mean = (1/N) Σ_n [x_n; μ_n]                   (the empirical mean, never shrunk),
    Σ    = (N·Ŝ + Φ) / (N + n0)                   (Ŝ the biased empirical covariance),

and the stand-in is the conditional of ``μ`` given ``x``: ``F_k = (Σ_xx⁻¹ Σ_xu)ᵀ``,
``e_k = mean_u − F_k mean_x``, covariance ``Σ_uu − F_k Σ_xx F_kᵀ`` plus the network's own
``Σ^L_k``. The fit is centred, so states with a large mean (the point mass's ``y`` runs from 5
to 40) do not bias it, and a step whose states do not vary (a deterministic ``x₀``) gets
``F_k = 0`` and the mean action: the weak prior on ``Σ_xx`` keeps it well posed.

Departure from GPS: at the first step GPS adds ``1e-8`` to every entry of the ``x`` block
(``sig_reg[:dX, :dX] = 1e-8``), a rank-one term that regularises one direction only; here it
is added on the diagonal, which keeps ``Σ_xx`` positive definite at a deterministic ``x₀``
even with the prior switched off. At the default strength the two differ by 6e-7 in an
``F_0`` of size 5 on noisily measured point-mass states, and not at all at a deterministic ``x₀``.
"""

from __future__ import annotations

import numpy as np
from scipy.linalg import LinAlgError, cho_factor, cho_solve

from ..controllers import LinearGaussianController
from ..numerics import symmetrise
from ..errors import UsageError, check_nonnegative, finite_array

FIRST_STEP_REGULARISATION = 1e-8
"""Added to the diagonal of ``Σ_xx`` at the first step only (GPS's first-step ``sig_reg``)."""
ACTION_PRIOR_SCALE = 1e-5
"""The prior scale of the action block relative to the state block (GPS's ``prior_cond``)."""


def linearize_policy(mean_fn, states: np.ndarray, policy_cov: np.ndarray,
                     prior_strength: float = 1e-4) -> LinearGaussianController:
    """Return the linear-Gaussian controller ``N(F_k x + e_k, Σ̄_k)`` that GPS fits to ``mean_fn`` on ``states``.

    Parameters
    ----------
    mean_fn : ``x [n, nx] -> μ(x) [n, nu]`` on the rows of ``states`` in C order, ``(n, k)`` with
        ``k`` fastest (e.g. :meth:`GaussianMLPPolicy.mean` with the matching steps)
    states : [N, K, nx] the states the policy acts on at each step (N ≥ 2)
    policy_cov : [K, nu, nu] or [nu, nu] the policy's own covariance ``Σ^L_k``
    prior_strength : ``s`` of the module docstring (GPS's policy prior ``strength``, 1e-4);
        0 fits the data alone, which needs states that vary in every direction after step 0
    """
    X = finite_array("states", states, ndim=3)
    if X.shape[0] < 2:
        raise UsageError(f"states must have shape (N >= 2, K, nx), got {X.shape}")
    s = float(check_nonnegative("prior_strength", prior_strength))
    N, K, nx = X.shape
    mu = finite_array("mean_fn(states)", mean_fn(X.reshape(N * K, nx)), shape=(N * K, None))  # a row per state
    nu = mu.shape[1]
    mu = mu.reshape(N, K, nu)
    try:
        cov_pol = np.broadcast_to(np.asarray(policy_cov, float), (K, nu, nu))
    except ValueError:
        raise UsageError(f"policy_cov must have shape ({K}, {nu}, {nu}) or ({nu}, {nu}), "
                         f"got {np.shape(policy_cov)}") from None
    Phi = s * np.diag(np.concatenate([np.ones(nx), np.full(nu, ACTION_PRIOR_SCALE)]))
    F, e, cov = np.empty((K, nu, nx)), np.empty((K, nu)), np.empty((K, nu, nu))
    for k in range(K):
        pts = np.hstack([X[:, k], mu[:, k]])
        mean = pts.mean(axis=0)
        d = pts - mean
        sigma = symmetrise((d.T @ d + Phi) / (N + s))  # N·Ŝ = dᵀd with weights 1/N
        if k == 0:
            sigma[:nx, :nx] += FIRST_STEP_REGULARISATION * np.eye(nx)
        Sxx, Sxu, Suu = sigma[:nx, :nx], sigma[:nx, nx:], sigma[nx:, nx:]
        try:
            factor = cho_factor(Sxx)
        except LinAlgError:
            raise UsageError(f"step {k}: the states' covariance is singular; give the linearisation a positive "
                             "prior_strength") from None
        F[k] = cho_solve(factor, Sxu).T
        e[k] = mean[nx:] - F[k] @ mean[:nx]
        cov[k] = symmetrise(Suu - F[k] @ Sxx @ F[k].T + cov_pol[k])
    return LinearGaussianController.from_covariance(F, e, cov, computed_by="policy linearisation")
