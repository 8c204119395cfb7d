"""Training schedules of the global policy's fit, by name (SPEC §9, paper §4.3).

- ``"paper"``: Adam, lr 1e-3, 4000 epochs × 50 minibatches × 25 per fit (200 000 steps), the
  paper's budget (SPEC §9).
- ``"default"`` (= ``"lbfgs"``): full-batch L-BFGS with a strong-Wolfe line search, stopped early
  when an epoch improves ``J`` by less than a relative ``tolerance``. On the point-mass data it
  reaches a lower ``J`` than the paper's schedule in a small fraction of its time
  (``benchmarks/bench_policy.py``).
- ``"adam-full-batch"``: Adam, lr 1e-2, full batch, early stopping (a first-order alternative).
"""

from __future__ import annotations

from typing import NamedTuple

from ..errors import UsageError

OPTIMIZERS = ("adam", "lbfgs")

SCHEDULES: dict[str, dict] = {
    # The paper's budget (SPEC §9) with GPS's Adam settings; never stops early.
    "paper": dict(
        optimizer="adam", learning_rate=1e-3, epochs=4000, batches_per_epoch=50, batch_size=25, tolerance=0.0, patience=1
    ),
    # Full-batch L-BFGS, 20 iterations per epoch, stopped once an epoch gains < 0.1 % of J.
    "lbfgs": dict(
        optimizer="lbfgs", learning_rate=1.0, epochs=100, batches_per_epoch=20, batch_size=None, tolerance=1e-3, patience=1
    ),
    # A first-order alternative: full-batch Adam with a larger step, stopped after 20 epochs
    # that together gain < 0.1 % of J.
    "adam-full-batch": dict(
        optimizer="adam", learning_rate=1e-2, epochs=500, batches_per_epoch=20, batch_size=None, tolerance=1e-3, patience=20
    ),
}
"""Training schedules by name; every field of :class:`TrainingSchedule`."""
SCHEDULES["default"] = SCHEDULES["lbfgs"]


class TrainingSchedule(NamedTuple):
    """A fully resolved training schedule (see :meth:`PolicySettings.resolved_schedule`)."""

    optimizer: str
    learning_rate: float
    epochs: int
    batches_per_epoch: int
    batch_size: int | None
    tolerance: float
    patience: int


def check_schedule(s: TrainingSchedule) -> TrainingSchedule:
    """Return ``s`` after checking every field; a bad one raises ``ValueError`` naming it."""
    if s.optimizer not in OPTIMIZERS:
        raise UsageError(f"optimizer must be one of {OPTIMIZERS}, got {s.optimizer!r}")
    for name in ("epochs", "batches_per_epoch", "patience"):
        if int(getattr(s, name)) != getattr(s, name) or getattr(s, name) < 1:
            raise UsageError(f"{name} must be a positive integer, got {getattr(s, name)!r}")
    if s.batch_size is not None and (int(s.batch_size) != s.batch_size or s.batch_size < 1):
        raise UsageError(f"batch_size must be a positive integer or None, got {s.batch_size!r}")
    if not s.learning_rate > 0:
        raise UsageError(f"learning_rate must be positive, got {s.learning_rate!r}")
    if not s.tolerance >= 0:
        raise UsageError(f"tolerance must be non-negative, got {s.tolerance!r}")
    if s.optimizer == "lbfgs" and s.batch_size is not None:
        raise UsageError(f"batch_size must be None for L-BFGS (it always uses the full batch), got {s.batch_size!r}")
    return s


def stop_early(history: list[float], s: TrainingSchedule) -> bool:
    """Return whether the last ``patience`` epochs improved ``J`` by less than ``tolerance·|J|``."""
    if s.tolerance <= 0 or len(history) <= s.patience:
        return False
    return history[-1 - s.patience] - history[-1] <= s.tolerance * abs(history[-1])
