"""The reproduction study's parameters: the paper's (full) and a quick setting for demos and tests."""

from __future__ import annotations

from dataclasses import dataclass

from .variants import VARIANTS, variant
from ..errors import UsageError, check_positive
from ..evaluation.fresh_rollouts import EVALUATION_ROLLOUTS
from ..evaluation.protocol import TEST_ROLLOUTS
from ..settings import Settings


@dataclass(frozen=True)
class StudyConfig(Settings):
    """Everything that decides a study's numbers (stored in ``summary.json`` beside them)."""

    KIND = "study setting"

    seeds: tuple[int, ...] = tuple(range(10))
    """Training seeds; every variant runs on each (the EM-GPS rows from that seed's baseline). Ten: the
    point-mass rows vary far more from seed to seed than within one, and three seeds' intervals
    do not separate the variants (``docs/study/report.md``, ten seeds, does)."""
    variants: tuple[str, ...] = tuple(v.name for v in VARIANTS)
    baseline_iterations: int = 10
    """Iterations of the GPS baselines (the task file's ``iterations``; GPS point-mass examples: 10)."""
    em_iterations: int = 9
    """EM iterations of EM-GPS (paper: I = 9)."""
    baseline_rollouts: int | None = None
    """Rollouts per condition and iteration of the baselines (``None``: each algorithm's default)."""
    em_rollouts: int = 10
    """Rollouts per condition and EM iteration (paper: S = 10)."""
    evaluation_rollouts: int = EVALUATION_ROLLOUTS
    """Fresh rollouts per condition of the per-iteration learning curves."""
    n_dists: int = 10
    """Test initial-state distributions (the paper's 10 starts)."""
    n_rollouts: int = TEST_ROLLOUTS
    """Rollouts per test distribution (the paper's 10 each: 100 test experiments)."""
    test_seed: int = 1000
    """Seed of the test set and of its rollouts: the same for every variant and training seed."""
    test_spread: float = 0.5
    """Standard deviation of the test starts' positions around the training starts (SPEC §10 [fill])."""
    tested_action_weight: float = 30.0
    """EM's penalty on the tested action in the rows that ask for it (*EM-GPS:MD/tested action* and
    *…/step input+tested action*; :attr:`EMSettings.tested_action_weight <emgps_casadi.em.EMSettings.tested_action_weight>`:
    in the success test's own units, the cost of reaching its edge). On the task's cost scale: 30 for the point mass
    (``docs/tested_action.md``); a system sets its own in :attr:`~emgps_casadi.tasks.System.study_defaults`."""

    def __post_init__(self):
        object.__setattr__(self, "seeds", tuple(int(s) for s in self.seeds))
        object.__setattr__(self, "variants", tuple(self.variants))
        if not self.seeds or len(set(self.seeds)) != len(self.seeds):
            raise UsageError(f"seeds: need distinct seeds, got {self.seeds}")
        for name in self.variants:
            v = variant(name)
            if v.is_emgps and v.start_from not in self.variants:
                raise UsageError(f"variants: {name!r} starts from {v.start_from!r}, which is not in the study")
        for name in ("baseline_iterations", "em_iterations", "em_rollouts", "n_dists"):
            if getattr(self, name) < 1:
                raise UsageError(f"{name}: must be at least 1, got {getattr(self, name)}")
        for name in ("evaluation_rollouts", "n_rollouts"):
            if getattr(self, name) < 2:
                raise UsageError(f"{name}: must be at least 2, got {getattr(self, name)}")
        check_positive("tested_action_weight", self.tested_action_weight)
        if self.test_spread < 0:
            raise UsageError(f"test_spread: must be non-negative, got {self.test_spread}")

    @classmethod
    def quick(cls, **changes) -> "StudyConfig":
        """A small study for demos (about 1.2 min on 2 cores, ``make demo``): one seed, GPS:MD for 10
        iterations and EM-GPS:MD from it for 5, on a test set of 4 × 10 experiments beside the
        optimum and the noise-blind LQR. On the point mass its table shows the study's result in
        miniature (GPS:MD's policy still far from the target, EM-GPS:MD's at the optimum's cost with
        nonzero success); one seed and 40 experiments make its figures anecdotes, not measurements.
        """
        base = dict(seeds=(0,), variants=("GPS:MD", "EM-GPS:MD"), baseline_iterations=10, em_iterations=5,
                    baseline_rollouts=None, em_rollouts=10, evaluation_rollouts=10, n_dists=4, n_rollouts=10)
        return cls(**{**base, **changes})

    @classmethod
    def for_task(cls, task, quick: bool = False, **changes) -> "StudyConfig":
        """The full (or quick) study with the task's system's own settings
        (:attr:`~emgps_casadi.tasks.System.study_defaults`, ``quick_study``), then ``changes``."""
        from ..tasks import system_class

        system = system_class(task.system)
        if quick:
            return cls.quick(**{**system.quick_study, **changes})
        return cls(**{**system.study_defaults, **changes})
