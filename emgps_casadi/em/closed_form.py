"""Closed-form conditional maximisers of the EM auxiliary functions (cross-checks of the M-step).

- :func:`ecm_gains`: with ``Σ_k`` fixed, the ``(F_k, e_k)`` maximising ``𝓛(θ, θ^i)`` of SPEC §5
  is a weighted least squares (ECM, soc-em-math-notes §3 (a)).
- :func:`action_moments` and :func:`state_action_mstep`: with the actions latent as well, the
  conditional law of ``u_k`` given ``(x_k, ζ_k)`` is Gaussian and the M-step is closed form
  (soc-em-math-notes §3, "alternative with a fully closed form").
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from ..controllers import LinearGaussianController
from ..inference import Moments, TVLGModel, closed_loop_gamma, closed_loop_noise
from ..inference.lgssm import effective_action_cov
from ..numerics import symmetrise
from ..errors import UsageError


def ecm_gains(model: TVLGModel, controller: LinearGaussianController, moments: Moments) -> LinearGaussianController:
    """Return the controller with ``(F_k, e_k)`` maximising ``𝓛`` at the controller's fixed ``Σ_k``.

    ``G_k = (B^Pᵀ Π_k⁻¹ B^P)⁻¹ B^Pᵀ Π_k⁻¹ (Ψ_k - Ā_k S_k) S_k⁻¹`` with ``G_k = [F_k, e_k]`` (SPEC §5).
    Exact for state feedback only: with measurement noise ``Π_k`` depends on ``F_k`` too.
    """
    if np.any(model.measurement_variance > 0):
        raise UsageError("the closed-form ECM gains need measurement_variance = 0; use the IPOPT M-step")
    Pi = closed_loop_noise(model, controller)
    BP, Abar = model.BP, model.Abar
    nx = model.nx
    G = np.empty((model.K, model.nu, nx + 1))
    for k in range(model.K):
        PiB = np.linalg.solve(Pi[k], BP[k])
        lhs = BP[k].T @ PiB
        rhs = PiB.T @ (moments.Psi[k] - Abar[k] @ moments.S[k])
        G[k] = np.linalg.solve(moments.S[k].T, np.linalg.solve(lhs, rhs).T).T
    return controller.with_params(F=G[:, :, :nx], e=G[:, :, nx])


class ActionMoments(NamedTuple):
    """Smoothed statistics of the latent actions, summed over sequences."""

    Euu: np.ndarray
    """[K, nu, nu] ``Σ_n E[u_k u_kᵀ]``."""
    Euz: np.ndarray
    """[K, nu, nx+1] ``Σ_n E[u_k z̄_kᵀ]``, ``z̄_k = [x_k; 1]``."""
    S: np.ndarray
    """[K, nx+1, nx+1] ``Σ_n E[z̄_k z̄_kᵀ]``."""
    N: int


def action_moments(model: TVLGModel, controller: LinearGaussianController, moments: Moments) -> ActionMoments:
    """Return the action statistics implied by the state moments at ``θ^i`` (the u-latent E-step).

    Given ``(x_k, ζ_k)``, ``u_k ~ N(G z̄ + K_u (ζ - Γ z̄), Σ - K_u B^P Σ)`` with
    ``K_u = Σ B^Pᵀ Π⁻¹``; with ``M = [G - K_u Γ, K_u]`` acting on ``[z̄; ζ]``,
    ``E[u z̄ᵀ] = M [S; Ψ]`` and ``E[uuᵀ] = N(Σ - K_u B^P Σ) + M [[S, Ψᵀ], [Ψ, Φ]] Mᵀ``.
    ``Σ`` is the effective action noise ``Σ_k + F_k diag(ϖ) F_kᵀ`` of a controller acting on
    measured states (the model's ``measurement_variance``).
    """
    Gamma = closed_loop_gamma(model, controller)
    Pi = closed_loop_noise(model, controller)
    Sig = effective_action_cov(model, controller)
    G = np.concatenate([controller.F, controller.e[:, :, None]], axis=2)
    K, nu = model.K, model.nu
    Euu = np.empty((K, nu, nu))
    Euz = np.empty((K, nu, model.nx + 1))
    for k in range(K):
        Ku = np.linalg.solve(Pi[k], model.BP[k] @ Sig[k]).T
        M = np.hstack([G[k] - Ku @ Gamma[k], Ku])
        joint = np.block([[moments.S[k], moments.Psi[k].T], [moments.Psi[k], moments.Phi[k]]])
        Euz[k] = M @ np.vstack([moments.S[k], moments.Psi[k]])
        cond = Sig[k] - Ku @ model.BP[k] @ Sig[k]
        Euu[k] = moments.N * cond + M @ joint @ M.T
        Euu[k] = symmetrise(Euu[k])
    return ActionMoments(Euu=Euu, Euz=Euz, S=moments.S, N=moments.N)


def state_action_mstep(model: TVLGModel, controller: LinearGaussianController, moments: Moments) -> LinearGaussianController:
    """Return the closed-form M-step of the u-latent auxiliary function.

    ``G_k = E[u z̄ᵀ] S_k⁻¹`` and ``Σ_k = (E[uuᵀ] - G_k E[z̄ uᵀ]) / N``. Closed form only for exact
    state feedback: with measurement noise the action noise ``Σ + F diag(ϖ) Fᵀ`` couples
    ``F`` and ``Σ`` (use the IPOPT M-step).
    """
    if np.any(model.measurement_variance > 0):
        raise UsageError("the closed-form state-action M-step needs measurement_variance = 0; use the IPOPT M-step")
    am = action_moments(model, controller, moments)
    nx = model.nx
    G = np.linalg.solve(np.swapaxes(am.S, 1, 2), np.swapaxes(am.Euz, 1, 2)).swapaxes(1, 2)
    Sig = (am.Euu - G @ np.swapaxes(am.Euz, 1, 2)) / am.N
    Sig = 0.5 * (Sig + np.swapaxes(Sig, 1, 2))
    return LinearGaussianController.from_covariance(G[:, :, :nx], G[:, :, nx], Sig, computed_by="closed-form M-step")


def state_action_expected_loglik(model: TVLGModel, controller: LinearGaussianController, am: ActionMoments) -> float:
    """Return the u-latent auxiliary ``Σ_k E log N(u_k; G_k z̄_k, Σ^eff_k)`` (its θ-dependent part)."""
    G = np.concatenate([controller.F, controller.e[:, :, None]], axis=2)
    Sig = effective_action_cov(model, controller)
    total = 0.0
    nu = controller.nu
    for k in range(controller.K):
        W = am.Euu[k] - G[k] @ am.Euz[k].T - am.Euz[k] @ G[k].T + G[k] @ am.S[k] @ G[k].T
        logdet = np.linalg.slogdet(Sig[k])[1]
        total += -0.5 * (am.N * (nu * np.log(2 * np.pi) + logdet) + np.trace(np.linalg.solve(Sig[k], W)))
    return float(total)
