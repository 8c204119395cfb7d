"""Settings of the three GPS baselines (SPEC §8; defaults from GPS's ``algorithm/config.py`` and its
point-mass examples, ``reference/gps-codebase-notes.md`` §3): one documented, frozen dataclass."""

from __future__ import annotations

from dataclasses import dataclass, field

from ..policy import PolicySettings
from ..errors import UsageError
from ..settings import Settings
from ..evaluation.fresh_rollouts import EVALUATION_ROLLOUTS

ALGORITHMS = ("gps-pi", "gps-ilqg", "gps-md")
"""GPS:PI (PI²-GPS, Chebotar et al. 2017), GPS:iLQG (PILQR-GPS, the same paper) and GPS:MD
(mirror-descent GPS, Montgomery & Levine 2016)."""

IDENTIFICATIONS = ("gps", "noise-aware")
"""How the model-based baselines fit their dynamics: ``"gps"`` regresses on the measured states
with the GMM prior, as GPS does (biased at ϖ > 0, SPEC §2.5); ``"noise-aware"`` identifies with
the true states latent (the toolbox's default fit). GPS:PI fits no dynamics."""

INITIALISATIONS = ("drift", "zero")
"""The local controllers the baselines start from: ``"drift"`` (no feedback, the constant
feed-forward whose open-loop drift reaches the target at the last step; the weak start of the EM
studies) or ``"zero"`` (GPS's ``init_pd`` with ``pos_gains = 0``: zero mean)."""


ALGORITHM_DEFAULTS = {
    "gps-pi": {"initialisation": "drift", "initial_variance": 1.0, "rollouts_per_condition": 30},
    "gps-ilqg": {"initialisation": "zero", "initial_variance": 5.0, "rollouts_per_condition": 20},
    "gps-md": {"initialisation": "zero", "initial_variance": 5.0, "rollouts_per_condition": 20},
}
"""Each algorithm's defaults for the settings left ``None``. The model-based two start from GPS's
``init_pd`` (zero mean) at GPS's point-mass variance 5 with 20 rollouts. PI² cannot: it moves the
mean by about one exploration standard deviation per iteration, and the optimum's first action
here is about 300 (velocity actuation), so from zero it stays near the start (measured: final
distance 13 after 10 iterations at variance 5); it starts from the drift controller at GPS's PI²
variance 1 with the 30 rollouts of GPS's PI² point-mass example."""


def _baseline_policy() -> PolicySettings:
    # GPS trains on the current iteration's samples only and sets Σ^L to the inverse of the
    # average controller precision (gps-codebase-notes §4); one thread: the network is tiny
    return PolicySettings(accumulate=False, covariance_rule="gps", num_threads=1)


@dataclass(frozen=True)
class GPSSettings(Settings):
    """Settings of :func:`~emgps_casadi.gps.run_gps`.

    ``iterations`` is not here: it is the task's (``Task.iterations``) unless the caller says
    otherwise. Per-step schedules (PILQR's) are given by their first and last value and
    interpolated linearly over the horizon, as GPS's ``np.linspace(…, T)``.
    """

    KIND = "GPS setting"

    algorithm: str = "gps-md"
    """One of :data:`ALGORITHMS`."""
    identification: str = "gps"
    """One of :data:`IDENTIFICATIONS` (ignored by ``"gps-pi"``)."""
    rollouts_per_condition: int | None = None
    """Samples of the local controller (GPS:PI: of the global policy after iteration 0) per
    condition and iteration; ``None``: the algorithm's (:data:`ALGORITHM_DEFAULTS`)."""
    evaluation_rollouts: int = EVALUATION_ROLLOUTS
    """Fresh rollouts per condition that evaluate the local controllers and the global policy on
    the true system after every iteration (never used for learning)."""
    initialisation: str | None = None
    """One of :data:`INITIALISATIONS`; ``None``: the algorithm's (:data:`ALGORITHM_DEFAULTS`)."""
    initial_variance: float | None = None
    """``Σ_k = initial_variance · I`` of the initial controllers; ``None``: the algorithm's. The KL
    steps are measured in units of this exploration: from 1.0, GPS:MD needs far more iterations."""

    # GPS:MD (C-step: KL-LQR against the policy linearisation; 'laplace' step rule)
    kl_step: float = 1.0
    """Per-step KL bound: ``ε = kl_step · step_mult · K`` (GPS's MD-GPS example: 1.0; its generic
    default 0.2 leaves the point mass at 605 / 527 after 10 iterations from the drift start at
    variance 1, against 275 / 240 with 1.0 at variance 5)."""
    min_step_mult: float = 0.5
    max_step_mult: float = 3.0
    """Bounds of GPS:MD's step multiplier: GPS's MD example's, the set its ``kl_step = 1`` belongs to
    (GPS's generic 0.01 / 10 with ``kl_step = 1`` allows 10 nats a step: on the noisy point mass with
    the GPS-style fit that gave a C-step the network could not follow, its policy diverging to 10⁷
    at iteration 3 on both seeds, `examples/gps_baselines.py`)."""
    linearization_prior_strength: float = 1e-4
    """Strength ``s`` of the normal-inverse-Wishart prior of the policy linearisation
    (:func:`~emgps_casadi.gps.linearize.linearize_policy`; GPS's constant policy prior
    ``strength``, default 1e-4): the prior adds ``s·I`` to the states' scatter and ``s`` to the
    sample count, so it only matters along directions in which the states barely vary (a
    deterministic ``x₀`` gets no gains); 0 fits the samples alone."""

    # GPS:iLQG (PILQR: per-step KL-LQR, PI² on the residual; 'res_percent' step rule)
    pilqr_kl_step: tuple[float, float] = (0.4, 0.2)
    pilqr_min_step_mult: tuple[float, float] = (0.01, 0.5)
    pilqr_max_step_mult: tuple[float, float] = (10.0, 5.0)
    residual_ratio_increase: float = 0.05
    """The step doubles where the residual is below this fraction of the cost-to-go ..."""
    residual_ratio_decrease: float = 0.2
    """... and halves where it is above this fraction (GPS's ``step_rule_res_ratio_inc/dec``)."""
    pilqr_pi2_kl_threshold: float = 1.0
    """KL bound of the residual PI² step's weights (GPS's PI² default ``kl_threshold``: 1.0)."""

    # PI² (GPS:PI's C-step and PILQR's residual step)
    pi2_kl_threshold: float = 2.0
    """KL bound of PI²'s per-step weights (GPS PI² point-mass example: 2.0)."""
    covariance_damping: float = 2.0
    min_temperature: float = 1e-3

    policy: PolicySettings = field(default_factory=_baseline_policy)
    """The S-step's network and training (GPS: current samples only, ``Σ^L`` by GPS's rule)."""
    seed: int = 0

    def __post_init__(self):
        for name, options in (("algorithm", ALGORITHMS), ("identification", IDENTIFICATIONS),
                              ("initialisation", INITIALISATIONS + (None,))):
            if getattr(self, name) not in options:
                raise UsageError(f"{name}: unknown option {getattr(self, name)!r} (choose one of {', '.join(options)})")
        for name in ("rollouts_per_condition", "evaluation_rollouts"):
            v = getattr(self, name)
            if v is None and name == "rollouts_per_condition":
                continue
            if isinstance(v, bool) or int(v) != v or v < 2:
                raise UsageError(f"{name}: expected an integer of at least 2, got {v!r}")
        if self.initial_variance is not None and not self.initial_variance > 0:
            raise UsageError(f"initial_variance: must be positive, got {self.initial_variance!r}")
        positive = ("kl_step", "pilqr_pi2_kl_threshold", "min_step_mult", "max_step_mult", "pi2_kl_threshold",
                    "min_temperature", "residual_ratio_increase", "residual_ratio_decrease")
        for name in positive:
            if not getattr(self, name) > 0:
                raise UsageError(f"{name}: must be positive, got {getattr(self, name)!r}")
        if self.min_step_mult > self.max_step_mult:
            raise UsageError(f"min_step_mult {self.min_step_mult} exceeds max_step_mult {self.max_step_mult}")
        for name in ("linearization_prior_strength", "covariance_damping"):
            if not getattr(self, name) >= 0:
                raise UsageError(f"{name}: must be non-negative, got {getattr(self, name)!r}")
        for name in ("pilqr_kl_step", "pilqr_min_step_mult", "pilqr_max_step_mult"):
            pair = tuple(float(v) for v in getattr(self, name))
            if len(pair) != 2 or not all(v > 0 for v in pair):
                raise UsageError(f"{name}: expected (first, last) positive values, got {getattr(self, name)!r}")
            object.__setattr__(self, name, pair)
        if self.residual_ratio_increase >= self.residual_ratio_decrease:
            raise UsageError("residual_ratio_increase must be below residual_ratio_decrease")
        if not isinstance(self.policy, PolicySettings):
            raise UsageError(f"policy: expected PolicySettings, got {type(self.policy).__name__}")

    def resolved(self, name: str):
        """Return the setting ``name``, the algorithm's default (:data:`ALGORITHM_DEFAULTS`) where it is ``None``."""
        value = getattr(self, name)
        return ALGORITHM_DEFAULTS[self.algorithm][name] if value is None else value

    @property
    def model_based(self) -> bool:
        """Whether the algorithm fits dynamics (GPS:PI is model-free)."""
        return self.algorithm != "gps-pi"
