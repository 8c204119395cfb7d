"""Hyper-parameters of the global policy and of its training (SPEC §9): one frozen dataclass."""

from __future__ import annotations

from dataclasses import dataclass

from .covariance import check_rule
from .network import ACTIVATIONS, INITIALISATIONS
from .schedules import OPTIMIZERS, SCHEDULES, TrainingSchedule, check_schedule
from ..errors import UsageError
from ..settings import Settings


@dataclass(frozen=True)
class PolicySettings(Settings):
    """Hyper-parameters of the global policy and of its training (SPEC §9).

    Fields left ``None`` take the value of the named ``schedule`` (:data:`SCHEDULES`).
    """

    KIND = "policy setting"

    hidden_sizes: tuple[int, ...] = (42, 42)
    """Widths of the hidden layers (GPS/paper: two layers of 42)."""
    activation: str = "relu"
    """Hidden activation (:data:`~emgps_casadi.policy.network.ACTIVATIONS`)."""
    init: str = "torch"
    """Weight initialisation: ``"torch"`` (default uniform) or ``"gps"`` (``N(0, 0.01²)``, zero biases)."""
    step_input: bool = False
    """Give the network the step index ``k / K`` as an extra input, ``μ^L(x̃, k/K)``, so that the
    mean can follow the local controllers' time-varying gains (SPEC §9); ``False`` is GPS's
    time-invariant ``μ^L(x̃)``."""
    schedule: str = "default"
    """Name of the training schedule: ``"default"`` (full-batch L-BFGS, early stopping), ``"paper"``
    (Adam, 4000 × 50 × 25), ``"lbfgs"`` (the same as ``"default"``), ``"adam-full-batch"``."""
    optimizer: str | None = None
    """``"adam"`` or ``"lbfgs"``."""
    learning_rate: float | None = None
    """Adam's step size (GPS: 1e-3); for L-BFGS the initial step of the line search (1)."""
    weight_decay: float = 5e-3
    """L2 penalty ``(λ/2)‖ζ‖²`` on all network parameters (GPS: 5e-3)."""
    epochs: int | None = None
    """Maximum number of epochs per fit."""
    batches_per_epoch: int | None = None
    """Optimiser steps per epoch: Adam minibatches, or L-BFGS iterations on the full batch."""
    batch_size: int | None = None
    """Adam minibatch size; ``None`` uses the full batch (always the case for L-BFGS)."""
    tolerance: float | None = None
    """Early stopping: stop when ``patience`` epochs improve ``J`` by less than ``tolerance·|J|``
    in total; ``0`` never stops early."""
    patience: int | None = None
    """Epochs over which the improvement is measured for early stopping."""
    validation_fraction: float = 0.2
    """Share of the rollouts held out of the fit to stop it (whole rollouts: the steps of one are
    correlated). ``validation_patience`` epochs that together lower their precision-weighted loss by less
    than ``tolerance`` (relative) end the fit, and the network returns to its best epoch: a
    fit stops where it starts to learn the training rollouts rather than the controllers. A
    held-out rollout stays out of every later fit. ``0``, or fewer than
    :data:`~emgps_casadi.policy.learner.MIN_VALIDATION_ROLLOUTS` rollouts: the training objective
    alone stops the fit (GPS); a schedule that never stops early (``tolerance = 0``, the paper's)
    holds none out. Measured on six of GPS:MD's S-steps on the point mass (1200 pairs
    each): 2.7× faster in all, the loss on the next iteration's rollouts 4 % lower on geometric
    average (from −19 % to +13 %); on ``benchmarks/bench_policy.py``'s 600 pairs 6 % higher."""
    validation_patience: int = 1
    """Epochs without a gain on the held-out rollouts before the fit ends (measured on GPS:MD's
    S-step data: 1 and 3 give the same loss on the next iteration's rollouts to a few per cent, 1 in
    two thirds of the time)."""
    covariance_rule: str = "paper"
    """``Σ^L`` rule: ``"paper"`` (eq. 22, averaged diagonal precisions) or ``"gps"``."""
    initial_variance: float = 0.1
    """``Σ^L_k`` before any fit, and for steps that have never had data (GPS ``init_var``)."""
    accumulate: bool = True
    """Keep the pairs of earlier fits and train on all of them (SPEC §9); ``False`` uses each fit's data alone."""
    seed: int = 1
    """Seed of the weight initialisation and of the minibatch order (GPS: 1)."""
    num_threads: int | None = None
    """Torch intra-op threads during a fit (restored afterwards); ``None`` leaves torch's setting.
    The networks are tiny, so one thread is usually fastest, and far faster on a busy machine."""

    def __post_init__(self):
        if self.schedule not in SCHEDULES:
            raise UsageError(f"unknown schedule {self.schedule!r}; choose one of {sorted(SCHEDULES)}")
        object.__setattr__(self, "hidden_sizes", tuple(int(h) for h in self.hidden_sizes))
        if not self.hidden_sizes or any(h < 1 for h in self.hidden_sizes):
            raise UsageError(f"hidden_sizes must be a non-empty tuple of positive ints, got {self.hidden_sizes}")
        if self.activation not in ACTIVATIONS:
            raise UsageError(f"activation must be one of {sorted(ACTIVATIONS)}, got {self.activation!r}")
        if not isinstance(self.step_input, bool):
            raise UsageError(f"step_input must be a bool, got {self.step_input!r}")
        if self.init not in INITIALISATIONS:
            raise UsageError(f"init must be one of {INITIALISATIONS}, got {self.init!r}")
        if self.optimizer is not None and self.optimizer not in OPTIMIZERS:
            raise UsageError(f"optimizer must be one of {OPTIMIZERS}, got {self.optimizer!r}")
        if self.weight_decay < 0:
            raise UsageError(f"weight_decay must be non-negative, got {self.weight_decay}")
        if self.num_threads is not None and (int(self.num_threads) != self.num_threads or self.num_threads < 1):
            raise UsageError(f"num_threads must be a positive integer or None, got {self.num_threads!r}")
        if not (isinstance(self.validation_fraction, (int, float)) and 0 <= self.validation_fraction <= 0.5):
            raise UsageError(f"validation_fraction must be a number in [0, 0.5], got {self.validation_fraction!r}")
        if isinstance(self.validation_patience, bool) or int(self.validation_patience) != self.validation_patience \
                or self.validation_patience < 1:
            raise UsageError(f"validation_patience must be a positive integer, got {self.validation_patience!r}")
        if not self.initial_variance > 0:
            raise UsageError(f"initial_variance must be positive, got {self.initial_variance}")
        check_rule(self.covariance_rule)
        self.resolved_schedule()  # validates the numbers

    def resolved_schedule(self) -> TrainingSchedule:
        """Return the schedule with every ``None`` field filled from the named preset."""
        preset = SCHEDULES[self.schedule]
        values = {f: preset[f] if getattr(self, f) is None else getattr(self, f) for f in TrainingSchedule._fields}
        return check_schedule(TrainingSchedule(**values))
