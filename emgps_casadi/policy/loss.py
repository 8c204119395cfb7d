"""The precision-weighted objective of the global policy's mean (SPEC §9, paper §4.3).

Minimising the (corrected) KL ``D(Π(·|x) ‖ π^c(·|x))`` over the mean network leaves its mean term
(paper §4.3 with the signs of its KL corrected, SPEC §9 [fill]), the precision-weighted regression

``J(ζ) = 1/(2N) Σ_n w_n (μ^L(x_n) - μ_n)ᵀ Σ̂_n⁻¹ (μ^L(x_n) - μ_n) + (λ/2) ‖ζ‖²``

with GPS's weight decay ``λ = 5e-3`` on every network parameter (cbfinn/gps
``policy_opt``, with its ``1/(2B)`` scaling).
"""

from __future__ import annotations

import numpy as np
import torch

from .network import DTYPE, GaussianMLPPolicy
from ..errors import UsageError


def weighted_sq(pred: torch.Tensor, target: torch.Tensor, precision: torch.Tensor) -> torch.Tensor:
    """Return ``(pred - target)ᵀ P (pred - target)`` per row, shape [N]."""
    d = pred - target
    return (d * torch.bmm(precision, d.unsqueeze(-1)).squeeze(-1)).sum(-1)


def precision_weighted_loss(
    policy: GaussianMLPPolicy,
    states: np.ndarray,
    target_means: np.ndarray,
    target_precisions: np.ndarray,
    sample_weight: np.ndarray | None = None,
    step_index: np.ndarray | None = None,
) -> float:
    """Return the data term ``1/(2N) Σ_n w_n (μ^L(x_n) - μ_n)ᵀ Σ̂_n⁻¹ (μ^L(x_n) - μ_n)``.

    This is the mean term of the paper's KL (§4.3), without the weight decay. ``states`` are
    observations ``[N, nx]``; ``step_index [N]`` is required for a policy with ``step_input``
    (it becomes part of the network input, :meth:`GaussianMLPPolicy.features`) and ignored otherwise.
    """
    if policy.step_input and step_index is None:
        raise UsageError("step_index is required: this policy takes the step index k as an input")
    X = torch.as_tensor(policy.features(states, step_index), dtype=DTYPE)
    M = torch.as_tensor(np.asarray(target_means, float), dtype=DTYPE)
    P = torch.as_tensor(np.asarray(target_precisions, float), dtype=DTYPE)
    with torch.no_grad():
        q = weighted_sq(policy.mean_tensor(X), M, P)
    w = np.ones(len(q)) if sample_weight is None else np.asarray(sample_weight, float)
    return float(0.5 * np.mean(w * q.numpy()))


def l2_penalty(policy: GaussianMLPPolicy) -> torch.Tensor:
    """Return ``‖ζ‖²`` over every network parameter."""
    return sum((p * p).sum() for p in policy.parameters())


def objective(policy: GaussianMLPPolicy, data, weight_decay: float) -> torch.Tensor:
    """Return ``J(ζ)`` on the full batch ``data = (X, M, P)`` (precisions already weighted)."""
    X, M, P = data
    return 0.5 * weighted_sq(policy.mean_tensor(X), M, P).mean() + 0.5 * weight_decay * l2_penalty(policy)
