"""Settings of the dynamics fit (SPEC §2): one documented, frozen dataclass.

Every default lives here. :meth:`DynamicsSettings.to_dict` and :meth:`DynamicsSettings.from_dict`
round-trip through JSON/TOML; unknown keys and unknown option values raise ``ValueError``
naming them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..costs import check_cost_channel
from ..errors import UsageError, check_nonnegative, check_positive, finite_array
from ..settings import Settings

METHODS = ("latent-ipopt", "latent-em", "bcls", "naive")
"""Identification methods: latent-state maximum likelihood by IPOPT or by EM (SPEC §2.5),
bias-compensated least squares, and the plain regression on the measured states."""

CONDITIONING_MEANS = ("empirical", "posterior")
"""Which mean the NIW posterior is conditioned at (SPEC §2.2)."""

FIT_ACTIONS = ("planned", "applied")
"""Which actions the model is fitted on: the ones the controller asked for, or the ones the system
received (clipped to its action bounds; :attr:`Trajectories.applied`)."""


@dataclass(frozen=True)
class DynamicsSettings(Settings):
    """Settings of :func:`~emgps_casadi.dynamics.fit_dynamics` (SPEC §2).

    Only ``measurement_variance`` has no default: the noise level is a property of the task
    (:meth:`for_task` reads it), and guessing it would silently bias the fit (SPEC §2.5).
    """

    KIND = "dynamics setting"
    RENAMED = {"measurement_noise": "measurement_variance", "random_state": "seed"}

    measurement_variance: float | tuple[float, ...]
    """ϖ, the known measurement-noise *variance* of ``x̃ = x + N(0, ϖ I)``: a number, or one
    variance per state dimension. ``0`` means the states are measured exactly."""

    method: str = "latent-ipopt"
    """How the pooled time-invariant model is identified (SPEC §2.5): ``"latent-ipopt"``
    (default: the Kalman likelihood with the true states latent, maximised by IPOPT with exact
    derivatives; tens of iterations), ``"latent-em"`` (the same likelihood by Shumway–Stoffer
    EM; thousands of iterations), ``"bcls"`` (least squares with the known noise moments
    subtracted) or ``"naive"`` (least squares on the measured states; biased, SPEC §2.5)."""

    buffer_length: int = 5
    """Number of recent fits (iterations) whose rollouts are pooled for the identification
    and for the GMM prior (GPS keeps 20 trajectories). Used by :class:`DynamicsFitter` and
    :class:`GMMPrior`; :func:`fit_dynamics` pools what it is given."""

    exploration_variance: float = 2.0
    """Smallest exploration variance the data-collecting controller should have. The fit
    cannot change the data it gets, but more exploration helps the identification more than
    more rollouts do (sysid-prototype-findings: 20 rollouts at variance 2 ≈ 50 at 0.5);
    :func:`~emgps_casadi.controllers.with_exploration` applies it to a controller."""

    prior_strength: float = 10.0
    """NIW prior strength in pseudo-samples, ``k0 = n0`` of SPEC §2.2. Per-step variation
    around the pooled fit is worth ``M / (M + prior_strength)``; GPS's GMM prior uses about 1.
    On the point mass (a time-invariant truth) 10 and 50 predict as well as the pooled fit,
    1 slightly worse (sysid-prototype-findings: TV n0 = 50 ≈ EM-TI)."""

    tv_iterations: int = 1
    """Refinement passes of the per-step (time-varying) model: each re-smooths the rollouts
    under the current per-step model and redoes the NIW posterior (a MAP-EM step with the
    prior held at the pooled fit). ``0`` smooths under the pooled model only, which leaves a
    bias that more data do not remove when the truth varies over time; each pass costs one
    smoother call. For a truly time-varying system use about 10 (the convergence test does);
    on the time-invariant point mass extra passes only add per-step noise (3 passes: +10 %
    one-step velocity error), hence the default of 1."""

    use_gmm: bool = True
    """Whether :class:`DynamicsFitter` fits a VB-GMM prior over the tuples (SPEC §2.1);
    without it, the NIW prior's ``[x; u]`` marginal and cost row are pooled over time."""

    gmm_max_clusters: int = 20
    """Most mixture components (GPS: 20)."""

    gmm_min_samples_per_cluster: int = 40
    """Components are capped at ``points / gmm_min_samples_per_cluster`` (GPS: 40)."""

    gmm_min_weight: float = 0.02
    """Components lighter than this are dropped (the authors: 2 %)."""

    gmm_max_iter: int = 100
    """VB iterations per GMM fit (the authors: 100)."""

    gmm_tol: float = 1e-5
    """Convergence tolerance of the GMM fit (the authors: 1e-5)."""

    gmm_mean_precision_prior: float = 1e-2
    """``mean_precision_prior`` of scikit-learn's ``BayesianGaussianMixture`` (the authors: 1e-2)."""

    regularization: float = 1e-6
    """Added to the ``[x, u]`` block of every joint covariance before conditioning (SPEC §2.2)."""

    min_variance: float = 1e-6
    """Eigenvalue floor of the noise covariances (``Σ^P_k``, the identified ``Q``, ``x1_cov``),
    so every output is symmetric positive definite."""

    cost_channel: str = "linear"
    """What the output row models: ``"linear"``, ``y = -β·Y`` (default: well conditioned at
    every cost level), or ``"exp"``, the paper's ``y = exp(-β·Y)``, which underflows to 0 for
    costs of a few hundred at ``β = 1`` (SPEC §1, §6)."""

    cost_scale: float = 0.01
    """β of the cost channel. With ``"linear"`` it only sets units (``-Y/100`` keeps the
    point-mass channel of order one); with ``"exp"`` it decides whether ``y`` underflows."""

    conditioning_mean: str = "empirical"
    """Mean at which the NIW joint is conditioned: ``"empirical"`` (GPS: the rollouts' mean, so
    the fitted offset passes through the data) or ``"posterior"`` (the NIW posterior mean)."""

    max_iterations: int = 3000
    """Cap on the EM iterations of ``"latent-em"`` (it needs 1.5k–2.6k from a cold start,
    SPEC §2.5). Reaching it is recorded in the fit report."""

    tolerance: float = 2e-4
    """EM stops when the log-likelihood gains less than this many nats in one iteration."""

    ipopt_tolerance: float = 1e-8
    """IPOPT's ``tol`` for the latent-state maximum likelihood."""

    ipopt_max_iterations: int = 500
    """IPOPT's ``max_iter`` for ``"latent-ipopt"``. It converges in tens of iterations (33 on
    the point mass at ``ϖ = 0.3``, 50 rollouts); the cap only bounds the cost of a failing
    solve (about 0.07 s per iteration there). Reaching it is recorded in the fit report."""

    process_noise_prior_strength: float = 0.0
    """``"latent-ipopt"``: the strength ``ν`` (in pseudo-transitions) of an inverse-Wishart prior
    ``IW(Q | ν ψ I, ν)`` on the pooled process noise, which shrinks the fitted ``Q`` towards
    ``process_noise_prior_scale`` (SPEC §2.5 fill; the point mass has no process noise, and a fitted
    ``Q`` inflates the planned late gains). ``0``: none, the maximum-likelihood fit."""

    process_noise_prior_scale: float = 1e-6
    """``ψ``: the per-dimension variance the process-noise prior shrinks ``Q`` towards."""

    fit_actions: str = "planned"
    """The actions the dynamics are fitted on (:data:`FIT_ACTIONS`; SPEC §2.5 fill [departure from GPS,
    opt-in]). ``"planned"`` (default, as GPS): the controller's actions. ``"applied"``: the actions as
    the system applied them, clipped to its bounds, which a linear model can explain: beyond the bounds
    the planned ones cannot be followed, and the fit absorbs the difference as process noise, or, where
    a prior keeps ``Q`` small, fails (``docs/em_process_noise_prior.md``). The point mass fits on the
    applied ones (its ``dynamics_defaults``)."""

    seed: int | None = 0
    """Seed of the GMM's initialisation (scikit-learn's ``random_state``)."""

    def __post_init__(self):
        if self.method not in METHODS:
            raise UsageError(f"method: unknown value {self.method!r} (choose from {', '.join(METHODS)})")
        check_cost_channel(self.cost_channel)
        if self.fit_actions not in FIT_ACTIONS:
            raise UsageError(f"fit_actions: unknown value {self.fit_actions!r} (choose from {', '.join(FIT_ACTIONS)})")
        if self.conditioning_mean not in CONDITIONING_MEANS:
            raise UsageError(
                f"conditioning_mean: unknown value {self.conditioning_mean!r} "
                f"(choose from {', '.join(CONDITIONING_MEANS)})"
            )
        w = np.atleast_1d(finite_array("measurement_variance", self.measurement_variance))
        if w.ndim != 1 or np.any(w < 0):
            raise UsageError(
                f"measurement_variance: must be a non-negative variance or one per state, got {self.measurement_variance!r}"
            )
        if w.size > 1 and (np.any(w == 0) and np.any(w > 0)):
            raise UsageError("measurement_variance: either all state dimensions are noisy or none is")
        object.__setattr__(
            self, "measurement_variance", float(w[0]) if w.size == 1 else tuple(float(v) for v in w)
        )
        positive = ("exploration_variance", "cost_scale", "tolerance", "ipopt_tolerance", "min_variance",
                    "process_noise_prior_scale")
        for name in positive:
            check_positive(name, getattr(self, name))
        nonneg = ("prior_strength", "regularization", "gmm_min_weight", "gmm_mean_precision_prior", "gmm_tol",
                  "process_noise_prior_strength")
        for name in nonneg:
            check_nonnegative(name, getattr(self, name))
        if self.gmm_min_weight >= 1:
            raise UsageError(f"gmm_min_weight: must be below 1, got {self.gmm_min_weight}")
        ints = {
            "buffer_length": 1, "max_iterations": 1, "ipopt_max_iterations": 1, "gmm_max_clusters": 1, "gmm_min_samples_per_cluster": 1,
            "gmm_max_iter": 1, "tv_iterations": 0,
        }
        for name, low in ints.items():
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < low:
                raise UsageError(f"{name}: must be an integer >= {low}, got {v!r}")
        if self.process_noise_prior_strength and self.method != "latent-ipopt":
            raise UsageError(f"process_noise_prior_strength: only the latent-ipopt identification has the prior, "
                             f"not method={self.method!r}")
        if not isinstance(self.use_gmm, bool):
            raise UsageError(f"use_gmm: expected True or False, got {self.use_gmm!r}")

    # -- helpers ---------------------------------------------------------------------------
    def measurement_covariance(self, nx: int) -> np.ndarray:
        """Return the measurement covariance ``ϖ I`` (or ``diag(ϖ)``), shape [nx, nx]."""
        w = np.atleast_1d(np.asarray(self.measurement_variance, dtype=float))
        if w.size not in (1, nx):
            raise UsageError(f"measurement_variance has {w.size} entries but the state has {nx} dimensions")
        return np.diag(np.broadcast_to(w, (nx,)).astype(float))

    @property
    def noise_free(self) -> bool:
        """Whether the states are measured exactly (``ϖ = 0``)."""
        return not np.any(np.asarray(self.measurement_variance) > 0)

    @classmethod
    def for_task(cls, task, **overrides) -> "DynamicsSettings":
        """Return settings whose ``measurement_variance`` is the task's (0 under ``noise.mode = "initial"``),
        with the task's system's own defaults (:attr:`~emgps_casadi.tasks.System.dynamics_defaults`), then ``overrides``."""
        from ..tasks import system_class

        noise = task.noise
        measurement_variance = noise.variance if noise.mode == "measurement" else 0.0
        defaults = dict(system_class(task.system).dynamics_defaults)
        if overrides.get("method", defaults.get("method", cls.method)) != "latent-ipopt":
            # a system's prior on the latent fit's process noise means nothing to the other methods
            for name in ("process_noise_prior_strength", "process_noise_prior_scale"):
                defaults.pop(name, None)
        return cls(measurement_variance=measurement_variance).replace(**{**defaults, **overrides})
