"""The predicted cost-to-go of a controller under a fitted model (soc-em-math-notes §5)."""

from __future__ import annotations

import numpy as np

from ..controllers import LinearGaussianController
from ..costs import QuadraticCost
from ..inference import TVLGModel
from ..numerics import symmetrise
from ..inference.lgssm import effective_action_cov


def predicted_cost_to_go(model: TVLGModel, controller: LinearGaussianController, cost: QuadraticCost,
                         m1=None, P1=None) -> float:
    """Return ``V = E[Σ_k Y_k(x_k, u_k)]`` under the model's state dynamics and ``controller``.

    The state moments are propagated forward in closed form: with ``u = F x + e + noise``,
    ``E[Y_k] = (m_k-x*)ᵀQx(m_k-x*) + tr Qx P_k + (F m_k + e - u*)ᵀQu(·) + tr Qu (F P_k Fᵀ + Σ_k)``.
    The model's ``measurement_noise`` ϖ accounts for a controller acting on ``x̃ = x + N(0, diag ϖ)``:
    its action noise is then ``Σ_k + F_k diag(ϖ) F_kᵀ``.
    """
    m = np.asarray(model.x1_mean if m1 is None else m1, dtype=float)
    P = np.asarray(model.x1_cov if P1 is None else P1, dtype=float)
    Qx, Qu, xs, us = cost.Qx, cost.Qu, cost.x_target, cost.u_target
    nx = model.nx
    S_eff = effective_action_cov(model, controller)
    total = 0.0
    for k in range(model.K):
        F, e = controller.F[k], controller.e[k]
        Su = S_eff[k]
        mu = F @ m + e
        total += (m - xs) @ Qx @ (m - xs) + np.trace(Qx @ P)
        total += (mu - us) @ Qu @ (mu - us) + np.trace(Qu @ (F @ P @ F.T + Su))
        A = model.Ad[k] + model.Bd[k] @ F
        Bd = model.Bd[k]
        m = A @ m + Bd @ e + model.cd[k]
        P = A @ P @ A.T + Bd @ Su @ Bd.T + model.Sigma_P[k, :nx, :nx]
        P = symmetrise(P)
    return float(total)
