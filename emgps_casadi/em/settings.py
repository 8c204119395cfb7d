"""Settings of the EM trajectory optimizer (SPEC §5–7): one documented, frozen dataclass."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..config import UsageError
from ..errors import check_nonnegative, check_positive
from ..settings import Settings
from ..evaluation.fresh_rollouts import EVALUATION_ROLLOUTS

OBSERVATION_MODES = ("quadratic", "target", "data", "simulated")
"""What the E-step conditions on (SPEC §6); see :mod:`emgps_casadi.em.observations`."""

COVARIANCE_UPDATES = ("shrink", "information", "mstep", "trace-constrained")
"""How ``Σ_k`` is updated after the M-step (SPEC §7): ``"shrink"`` (``U_k ← max(floor, sigma_shrink·U_k)``,
the one update of ``step_rule="newton"``), ``"information"`` (paper eqs. 17–18), ``"mstep"`` (the
M-step's ``Σ``), ``"trace-constrained"`` (``tr Σ_k ≤ tr Σ_k^i``)."""

STEP_RULES = ("newton", "paper")
"""How ``θ`` moves each iteration (SPEC §7b): ``"newton"`` (default: ``Σ`` held at the executed noise,
Levenberg–Marquardt on ``L_θ(Y)`` over ``(F, e)`` in EM's metric, see :mod:`~emgps_casadi.em.steps`,
then the covariance update) or ``"paper"`` (the full M-step over ``(F, e, Σ)`` and then the
covariance update, as the paper writes it)."""

NEWTON_COORDINATES = ("both", "mean-centred", "raw")
"""The coordinates of the Newton step (SPEC §7b; :func:`~emgps_casadi.em.steps.mean_centred_coordinates`):
``"mean-centred"`` (``u_k = F_k (x̃_k − m̂_k) + ē_k``, so a gain does not move the mean action),
``"raw"`` (the stored ``(F, e)``), or ``"both"`` (each try takes the step in both and keeps the
one that raises ``L`` more)."""

NEWTON_SOLVERS = ("dense", "stagewise")
"""How the Newton step is computed (SPEC §7b): ``"dense"`` (default: the ``(K·q)²`` Hessian and its
eigensystem, the saddle-free step of :mod:`~emgps_casadi.em.steps`, O(K³)) or ``"stagewise"`` (a
Riccati recursion on the filter's stages, O(K), damped until the local model is concave instead of
saddle-free; :mod:`~emgps_casadi.em.stagewise`)."""

LATENTS = ("state", "state-action")
"""Which auxiliary function the M-step maximises: ``"state"`` (SPEC §5, actions marginalised
into the closed loop) or ``"state-action"`` (actions latent too, soc-em-math-notes §3; it has a
closed-form M-step and more missing information)."""


PAPER_ITERATION = {"step_rule": "paper", "covariance_update": "information", "cost_weight": 1.0, "noise_aware": False}
"""The fields that make :meth:`EMSettings.paper` the paper's iteration (λ - 1 = 1, noise-blind)."""


@dataclass(frozen=True)
class EMSettings(Settings):
    """Settings of :class:`~emgps_casadi.em.EMTrajectoryOptimizer`.

    An impossible value raises :class:`~emgps_casadi.config.UsageError` (a ``ValueError``) whose
    message starts with the field's name.
    """

    KIND = "EM setting"
    RENAMED = {"temperature": "cost_weight", "ipopt_tol": "ipopt_tolerance", "ipopt_max_iter": "ipopt_max_iterations"}

    step_rule: str = "newton"
    """See :data:`STEP_RULES`. Measured on the exact point mass (``docs/em_optimum.md``): from the
    noise-blind LQR ``"newton"`` reaches the exact-model optimum within 0.1 % in 5 iterations,
    where ``"paper"`` leaves the LQR where it is (its fixed point)."""

    mode: str = "quadratic"
    """Observation mode (SPEC §6): ``"quadratic"`` (default: exact Gaussian pseudo-observations
    of the cost, the one mode that lowered the true cost-to-go in our study, see
    ``docs/em_observation_modes.md``), ``"target"`` (condition on zero cost), ``"data"`` (the
    rollouts' cost channel: identification) or ``"simulated"`` (one sequence drawn from the
    fitted model, as the authors' scripts did)."""

    covariance_update: str = "shrink"
    """``"shrink"`` (default, and the only choice with ``step_rule="newton"``): each ``U_k`` is
    multiplied by ``sigma_shrink`` and its diagonal floored at ``chol_floor``. With
    ``step_rule="paper"``: ``"information"`` (paper eqs. 17–18, ``σ ← 𝓘_Σ σ`` with the SPEC §7
    safeguards), ``"mstep"`` (the M-step's ``Σ``) or ``"trace-constrained"`` (M-step subject to
    ``tr Σ_k ≤ tr Σ_k^i``, monotone by construction). Why not ``"information"`` with Newton:
    measured on the exact point mass at the unbiased cost weight 0.01, the pseudo-observations
    carry little information, ``𝓘_Σ ≈ I`` and ``Σ`` shrank about 5 % per iteration (from
    ``Σ = 0.25 I``); a Newton step of ``L_θ(Y)`` in ``σ`` made it *grow* from the drift start
    (30 → 58 in four iterations: ``log E exp(-T·cost)`` is risk-seeking far from the optimum),
    while the expected cost always falls with ``Σ``."""

    latent: str = "state"
    """Auxiliary function of the M-step, see :data:`LATENTS`."""

    noise_aware: bool = True
    """Whether the closed loop accounts for the controller acting on measured states
    (``u = F x̃ + e``: extra action noise ``F diag(ϖ) Fᵀ`` with the model's ϖ). On (default) is
    the exact closed loop: without it the noise-blind LQR is EM's fixed point (late gains ≈ 20,
    0 % success, SPEC §7b). With ``step_rule="paper"`` it mostly re-parameterises ``Σ`` (the
    M-step hides ``F ϖ Fᵀ`` in ``Σ``); ``"newton"`` holds ``Σ`` so the gains see the noise."""

    cost_weight: float = 0.01
    """``λ - 1`` of the quadratic mode: the pseudo-observations carry ``exp(-(λ-1) Y_k)``. Exact
    inference on them maximises ``log E exp(-(λ-1) cost)``, a risk-seeking objective: its
    maximiser costs +10.8 % at 1, +0.10 % at 0.1 and equals the optimum at 0.01 (SPEC §7b).
    A large weight is a bias, not a speed; the Newton step does not slow down when it is small."""

    newton_steps: int = 5
    """``"newton"``: Levenberg–Marquardt steps on ``L_θ(Y)`` per EM iteration (each one exact
    Hessian). From the noise-blind LQR about 13 steps reach the optimum, from the drift start
    about 60 (``docs/em_optimum.md``)."""

    newton_coordinates: str = "mean-centred"
    """``"newton"``: see :data:`NEWTON_COORDINATES`."""

    newton_solver: str = "dense"
    """``"newton"``: see :data:`NEWTON_SOLVERS`."""

    newton_gradient_tol: float = 0.0
    """``"newton"``: stop the iteration once the Jacobi-scaled gradient's norm is at most this (0: only
    ``newton_steps`` or a vanishing rise stop it)."""

    tested_action_weight: float = 0.0
    """The weight ``w`` of a penalty ``w · (u − c)ᵀ W (u − c)`` on the action the task's success test looks
    at, in the test's ellipse units (:class:`~emgps_casadi.costs.TestedActionPenalty`; SPEC §10
    [departure]). 0 (default) is the paper's objective. On the exact point mass ``w = 30`` takes the
    optimum's success from about 70 % to 100 % for a true cost within 0.01 % (``docs/tested_action.md``):
    the test hinges on one nearly free gain."""

    newton_damping: float = 1e-3
    """``"newton"``: the initial damping ``μ`` of the Newton step (relative to the largest curvature); it is
    adapted from the ratio of actual to predicted rise and carried from iteration to iteration."""

    sigma_shrink: float = 0.5
    """``"shrink"``: per iteration each ``U_k`` is multiplied by this (then floored), so ``Σ``
    cannot collapse in one step: from ``Σ = 0.5 I`` it reaches the floor in 7 iterations."""

    chol_floor: float = 0.01
    """Lower bound on the diagonal of the Cholesky factors ``U_k``: each conditional variance of
    ``Σ_k`` (``U_k[j, j]²``, the variance of ``u_j`` given the components before it) is at least
    ``floor²``, so ``det Σ_k ≥ floor^(2 nu)``; it does not bound ``Σ_k``'s smallest eigenvalue.
    The cost sequence does not identify ``Σ`` (SPEC §5 [fill], G4)."""

    iw_prior_dof: float = 0.0
    """Inverse-Wishart prior on ``Σ_k`` (SPEC §5): degrees of freedom beyond ``nu + 1``;
    0 switches the prior off. With a prior, EM maximises the log posterior (MAP-EM)."""

    iw_prior_scale: float = 0.1
    """Prior mode of ``Σ_k`` is ``iw_prior_scale · I``."""

    inner_iterations: int = 1
    """EM iterations on each fitted model within one iteration of :meth:`run`."""

    rollouts_per_condition: int = 10
    """``S``: rollouts per condition and iteration in :meth:`run` (paper: 10)."""

    evaluation_rollouts: int = EVALUATION_ROLLOUTS
    """Fresh rollouts per condition used by :meth:`run` to measure the true cost-to-go (at least 2,
    for its standard error)."""

    ipopt_tolerance: float = 1e-10
    """IPOPT's ``tol`` for the M-step of ``step_rule="paper"``."""

    newton_fallback_tol: float = 1e-6
    """``"newton"``: IPOPT's ``tol`` for the EM step that is only the fallback, compared with the
    Newton step by ``L``. Measured from the noise-blind LQR (K = 30, N = 10): 3 IPOPT iterations
    at 1e-6 against 17 at 1e-10, the same ``L`` to 1e-9."""

    ipopt_max_iterations: int = 200
    """IPOPT's ``max_iter`` for the M-step."""

    backtracking_steps: int = 8
    """Halvings of the information update's ``σ`` towards the M-step's ``Σ`` (``F`` and ``e``
    stay at the M-step's) before it is rejected and the M-step's ``Σ`` kept."""

    revert_on_rise: bool = False
    """A trust region on the true system for :meth:`run` on nonlinear systems (SPEC §12 [fill]):
    keep a step only if the controller's true cost on fresh rollouts did not rise by more than two
    standard errors of the difference; otherwise go back to the controller before it and take half
    the step from there (``F, e`` interpolated towards the EM solution), doubling the fraction
    again, up to a full step, after each kept one. Off by default; on for both built-in systems
    through their ``em_defaults``: the Reacher, where a full step of the local model overshoots
    (measured: 0.070 → 0.173 at iteration 6 of condition 0 without it), and the point mass, whose
    model holds only inside the action bounds (``docs/point_mass_step_guard.md``). A run with the
    guard evaluates every iteration on the same random numbers, so its per-iteration evaluations
    differ from an unguarded run's even where it never reverts; its controllers do not."""

    clamp_to_action_bounds: bool = False
    """After each EM step in :meth:`run`, hold every component of the controller's mean action that the
    fitted model's mean trajectory takes beyond the environment's action bounds at the bound, its row
    of ``F_k`` zeroed (box-constrained DDP's clamped dimensions; :mod:`~emgps_casadi.em.action_box`,
    SPEC §12 [departure]). Off by default: the paper's EM knows no bounds. Measured on the Reacher from
    the PD start with the fit on the applied actions (``docs/reacher_action_bounds.md``)."""

    seed: int | None = 0
    """Seed of the sampling in :meth:`run` and of the ``simulated`` mode."""

    @classmethod
    def for_task(cls, task, paper: bool = False, **changes) -> "EMSettings":
        """Return the settings EM runs with on ``task``: the defaults, then the task's system's own
        (:attr:`~emgps_casadi.tasks.System.em_defaults`), then the paper's iteration where
        ``paper`` (:meth:`paper`: its fields are what makes it the paper's), then ``changes``.

        A value in ``changes`` always wins, also one equal to the package's default
        (``revert_on_rise=False`` turns the guard off on a system that turns it on)."""
        from ..tasks import system_class

        return cls().replace(**{**system_class(task.system).em_defaults, **(PAPER_ITERATION if paper else {}), **changes})

    def __post_init__(self):
        for name, options in (("step_rule", STEP_RULES), ("mode", OBSERVATION_MODES), ("covariance_update", COVARIANCE_UPDATES), ("latent", LATENTS),
                              ("newton_coordinates", NEWTON_COORDINATES), ("newton_solver", NEWTON_SOLVERS)):
            if getattr(self, name) not in options:
                raise UsageError(f"{name}: unknown value {getattr(self, name)!r} (choose from {', '.join(options)})")
        if (self.covariance_update == "shrink") != (self.step_rule == "newton"):
            raise UsageError(
                f"covariance_update: {self.covariance_update!r} does not go with step_rule={self.step_rule!r} "
                '("newton" takes "shrink"; "paper" takes information, mstep or trace-constrained)'
            )
        if self.seed is not None and (isinstance(self.seed, bool) or not isinstance(self.seed, (int, np.integer))
                                      or self.seed < 0):
            raise UsageError(f"seed: must be a non-negative integer or None, got {self.seed!r}")
        for name in ("cost_weight", "chol_floor", "iw_prior_scale", "ipopt_tolerance", "newton_fallback_tol", "newton_damping"):
            check_positive(name, getattr(self, name))
        for name in ("noise_aware", "revert_on_rise", "clamp_to_action_bounds"):
            if not isinstance(getattr(self, name), bool):
                raise UsageError(f"{name}: expected True or False, got {getattr(self, name)!r}")
        check_nonnegative("newton_gradient_tol", self.newton_gradient_tol)
        check_nonnegative("tested_action_weight", self.tested_action_weight)
        if not (isinstance(self.sigma_shrink, (int, float)) and 0 < self.sigma_shrink <= 1):
            raise UsageError(f"sigma_shrink: must be in (0, 1], got {self.sigma_shrink!r}")
        check_nonnegative("iw_prior_dof", self.iw_prior_dof)
        for name, low in (("inner_iterations", 1), ("rollouts_per_condition", 1), ("evaluation_rollouts", 2),
                          ("ipopt_max_iterations", 1), ("backtracking_steps", 0), ("newton_steps", 1)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < low:
                raise UsageError(f"{name}: must be an integer >= {low}, got {v!r}")

    @classmethod
    def paper(cls, **changes) -> "EMSettings":
        """Return the paper's iteration as this toolbox first implemented it: full M-step over
        ``(F, e, Σ)``, the information update, ``λ - 1 = 1``, noise-blind closed loop."""
        return cls().replace(**{**PAPER_ITERATION, **changes})
