"""The predicted cost-to-go of a controller under a fitted model (soc-em-math-notes §5, SPEC §12)."""

from __future__ import annotations

import numpy as np

from ..controllers import LinearGaussianController
from ..costs import QuadraticCost, QuadraticExpansion, expand_along
from ..inference import TVLGModel
from ..numerics import symmetrise
from ..inference.lgssm import effective_action_cov
from .observations import as_expansion


def predicted_cost_to_go(model: TVLGModel, controller: LinearGaussianController, cost, m1=None, P1=None) -> float:
    """Return ``V = E[Σ_k ℓ_k(x_k, u_k)]`` under the model's state dynamics and ``controller``.

    ``cost`` is a :class:`QuadraticCost` (exact), a :class:`QuadraticExpansion`, or any cost of
    the task protocol, which is then expanded along the controller's own mean trajectory on the
    model (its final term folded into the last step; SPEC §12), so ``V`` is its second-order
    estimate. The state moments are propagated forward in closed form: with
    ``u = F x + e + noise`` the joint moments of ``y = [x; u]`` are ``[m; F m + e]`` and
    ``[[P, P Fᵀ], [F P, F P Fᵀ + Σ_k]]``, and ``E[½ yᵀ C y + cᵀ y + k]`` is exact for them.
    The model's ``measurement_variance`` ϖ accounts for a controller acting on
    ``x̃ = x + N(0, diag ϖ)``: its action noise is then ``Σ_k + F_k diag(ϖ) F_kᵀ``.
    """
    m = np.asarray(model.x1_mean if m1 is None else m1, dtype=float)
    P = np.asarray(model.x1_cov if P1 is None else P1, dtype=float)
    if isinstance(cost, (QuadraticCost, QuadraticExpansion)):
        expansion = as_expansion(cost, model.K)
    else:
        expansion = expand_along(cost, model, controller, m)
    nx, nu, K = model.nx, model.nu, model.K
    S_eff = effective_action_cov(model, controller)
    means = np.empty((K, nx + nu))
    covs = np.empty((K, nx + nu, nx + nu))
    for k in range(K):
        F, e = controller.F[k], controller.e[k]
        Su = S_eff[k]
        means[k] = np.concatenate([m, F @ m + e])
        PF = P @ F.T
        covs[k] = np.block([[P, PF], [PF.T, F @ PF + Su]])
        A = model.Ad[k] + model.Bd[k] @ F
        Bd = model.Bd[k]
        m = A @ m + Bd @ e + model.cd[k]
        P = symmetrise(A @ P @ A.T + Bd @ Su @ Bd.T + model.Sigma_P[k, :nx, :nx])
    return float(np.sum(expansion.expected(means, covs)))
