"""Settings of the EM trajectory optimizer (SPEC §5–7): one documented, frozen dataclass."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

OBSERVATION_MODES = ("quadratic", "target", "data", "simulated")
"""What the E-step conditions on (SPEC §6); see :mod:`emgps_casadi.em.observations`."""

COVARIANCE_UPDATES = ("information", "mstep", "trace-constrained")
"""How ``Σ_k`` is updated after the M-step (SPEC §7)."""

LATENTS = ("state", "state-action")
"""Which auxiliary function the M-step maximises: ``"state"`` (SPEC §5, actions marginalised
into the closed loop) or ``"state-action"`` (actions latent too, soc-em-math-notes §3; it has a
closed-form M-step and more missing information)."""


@dataclass(frozen=True)
class EMSettings:
    """Settings of :class:`~emgps_casadi.em.EMTrajectoryOptimizer`."""

    mode: str = "quadratic"
    """Observation mode (SPEC §6): ``"quadratic"`` (default: exact Gaussian pseudo-observations
    of the cost, the one mode that lowered the true cost-to-go in our study, see
    ``docs/em_observation_modes.md``), ``"target"`` (condition on zero cost), ``"data"`` (the
    rollouts' cost channel: identification) or ``"simulated"`` (one sequence drawn from the
    fitted model, as the authors' scripts did)."""

    covariance_update: str = "information"
    """``"information"`` (paper eqs. 17–18, ``σ ← 𝓘_Σ σ`` with the SPEC §7 safeguards),
    ``"mstep"`` (keep the M-step's ``Σ``) or ``"trace-constrained"`` (M-step subject to
    ``tr Σ_k ≤ tr Σ_k^i``, monotone by construction)."""

    latent: str = "state"
    """Auxiliary function of the M-step, see :data:`LATENTS`."""

    noise_aware: bool = False
    """Whether the closed loop accounts for the controller acting on measured states
    (``u = F x̃ + e``: extra action noise ``F diag(ϖ) Fᵀ`` with the model's ϖ). Off (default), EM
    plans as if it saw the true state. On is the exact model, but in our study it shrank ``Σ``
    faster, the information update was never accepted, and 9 iterations lowered the true
    cost-to-go less (-55 % against -63 %, ``docs/em_observation_modes.md``)."""

    temperature: float = 1.0
    """``λ - 1`` of the quadratic mode: the pseudo-observations carry ``exp(-(λ-1) Y_k)``."""

    chol_floor: float = 0.01
    """Lower bound on the diagonal of the Cholesky factors ``U_k`` (so ``Σ_k ⪆ floor²·I``):
    the cost sequence does not identify ``Σ`` (SPEC §5 [fill], G4)."""

    iw_prior_dof: float = 0.0
    """Inverse-Wishart prior on ``Σ_k`` (SPEC §5): degrees of freedom beyond ``nu + 1``;
    0 switches the prior off. With a prior, EM maximises the log posterior (MAP-EM)."""

    iw_prior_scale: float = 0.1
    """Prior mode of ``Σ_k`` is ``iw_prior_scale · I``."""

    inner_iterations: int = 1
    """EM iterations on each fitted model within one iteration of :meth:`run`."""

    rollouts_per_condition: int = 10
    """``S``: rollouts per condition and iteration in :meth:`run` (paper: 10)."""

    evaluation_rollouts: int = 100
    """Fresh rollouts per condition used by :meth:`run` to measure the true cost-to-go."""

    ipopt_tol: float = 1e-10
    """IPOPT's ``tol`` for the M-step."""

    ipopt_max_iter: int = 200
    """IPOPT's ``max_iter`` for the M-step."""

    backtracking_steps: int = 8
    """Halvings of the information update towards the M-step's ``Σ`` before it is rejected."""

    seed: int | None = 0
    """Seed of the sampling in :meth:`run` and of the ``simulated`` mode."""

    def __post_init__(self):
        for name, options in (("mode", OBSERVATION_MODES), ("covariance_update", COVARIANCE_UPDATES), ("latent", LATENTS)):
            if getattr(self, name) not in options:
                raise ValueError(f"{name}: unknown value {getattr(self, name)!r} (choose from {', '.join(options)})")
        for name in ("temperature", "chol_floor", "iw_prior_scale", "ipopt_tol"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and np.isfinite(v) and v > 0):
                raise ValueError(f"{name}: must be a positive number, got {v!r}")
        if not isinstance(self.noise_aware, bool):
            raise ValueError(f"noise_aware: expected True or False, got {self.noise_aware!r}")
        if not (np.isfinite(self.iw_prior_dof) and self.iw_prior_dof >= 0):
            raise ValueError(f"iw_prior_dof: must be a non-negative number, got {self.iw_prior_dof!r}")
        for name, low in (("inner_iterations", 1), ("rollouts_per_condition", 1), ("evaluation_rollouts", 1),
                          ("ipopt_max_iter", 1), ("backtracking_steps", 0)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < low:
                raise ValueError(f"{name}: must be an integer >= {low}, got {v!r}")

    def replace(self, **changes) -> "EMSettings":
        """Return a validated copy with some fields replaced (unknown names raise ``ValueError``)."""
        known = {f.name for f in dataclasses.fields(self)}
        unknown = sorted(set(changes) - known)
        if unknown:
            raise ValueError(f"{unknown[0]}: unknown EM setting (known: {', '.join(sorted(known))})")
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)
