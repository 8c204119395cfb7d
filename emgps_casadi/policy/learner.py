"""Supervised learning of the global policy from the local controllers: the guided step (SPEC §9, paper §4.3).

Minimising the (corrected) KL ``D(Π(·|x) ‖ π^c(·|x))`` over the mean network leaves its mean term
(paper §4.3 with the signs of its KL corrected, SPEC §9 [fill]), the precision-weighted regression

``J(ζ) = 1/(2N) Σ_n w_n (μ^L(x_n) - μ_n)ᵀ Σ̂_n⁻¹ (μ^L(x_n) - μ_n) + (λ/2) ‖ζ‖²``

with GPS's weight decay ``λ = 5e-3`` on every network parameter (cbfinn/gps
``policy_opt``, with its ``1/(2B)`` scaling). The covariance term has the closed form of eq. 22 (SPEC §9)
(:mod:`.covariance`). Pairs are accumulated over the EM iterations and the network is warm-started.

Two optimisers, by schedule:

- ``"paper"``: Adam, lr 1e-3, 4000 epochs × 50 minibatches × 25 per fit (200 000 steps), the
  paper's budget (SPEC §9).
- ``"default"`` (= ``"lbfgs"``): full-batch L-BFGS with a strong-Wolfe line search, stopped early
  when an epoch improves ``J`` by less than a relative ``tolerance``. On the point-mass data it
  reaches a lower ``J`` than the paper's schedule in a small fraction of its time
  (``benchmarks/bench_policy.py``).
- ``"adam-full-batch"``: Adam, lr 1e-2, full batch, early stopping (a first-order alternative).
"""

from __future__ import annotations

import dataclasses
import logging
import time
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import torch

from .covariance import check_rule, policy_variance_from_precisions
from .network import ACTIVATIONS, DTYPE, INITIALISATIONS, GaussianMLPPolicy

log = logging.getLogger(__name__)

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


@dataclass(frozen=True)
class PolicySettings:
    """Hyper-parameters of the global policy and of its training (SPEC §9).

    Fields left ``None`` take the value of the named ``schedule`` (:data:`SCHEDULES`).
    """

    hidden_sizes: tuple[int, ...] = (42, 42)
    """Widths of the hidden layers (GPS/paper: two layers of 42)."""
    activation: str = "relu"
    """Hidden activation (:data:`~emgps_casadi.policy.network.ACTIVATIONS`)."""
    init: str = "torch"
    """Weight initialisation: ``"torch"`` (default uniform) or ``"gps"`` (``N(0, 0.01²)``, zero biases)."""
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
            raise ValueError(f"unknown schedule {self.schedule!r}; choose one of {sorted(SCHEDULES)}")
        object.__setattr__(self, "hidden_sizes", tuple(int(h) for h in self.hidden_sizes))
        if not self.hidden_sizes or any(h < 1 for h in self.hidden_sizes):
            raise ValueError(f"hidden_sizes must be a non-empty tuple of positive ints, got {self.hidden_sizes}")
        if self.activation not in ACTIVATIONS:
            raise ValueError(f"activation must be one of {sorted(ACTIVATIONS)}, got {self.activation!r}")
        if self.init not in INITIALISATIONS:
            raise ValueError(f"init must be one of {INITIALISATIONS}, got {self.init!r}")
        if self.optimizer is not None and self.optimizer not in OPTIMIZERS:
            raise ValueError(f"optimizer must be one of {OPTIMIZERS}, got {self.optimizer!r}")
        if self.weight_decay < 0:
            raise ValueError(f"weight_decay must be non-negative, got {self.weight_decay}")
        if self.num_threads is not None and (int(self.num_threads) != self.num_threads or self.num_threads < 1):
            raise ValueError(f"num_threads must be a positive integer or None, got {self.num_threads!r}")
        if not self.initial_variance > 0:
            raise ValueError(f"initial_variance must be positive, got {self.initial_variance}")
        check_rule(self.covariance_rule)
        self.resolved_schedule()  # validates the numbers

    def resolved_schedule(self) -> TrainingSchedule:
        """Return the schedule with every ``None`` field filled from the named preset."""
        preset = SCHEDULES[self.schedule]
        values = {f: preset[f] if getattr(self, f) is None else getattr(self, f) for f in TrainingSchedule._fields}
        s = TrainingSchedule(**values)
        if s.optimizer not in OPTIMIZERS:
            raise ValueError(f"optimizer must be one of {OPTIMIZERS}, got {s.optimizer!r}")
        for name in ("epochs", "batches_per_epoch", "patience"):
            if int(getattr(s, name)) != getattr(s, name) or getattr(s, name) < 1:
                raise ValueError(f"{name} must be a positive integer, got {getattr(s, name)!r}")
        if s.batch_size is not None and (int(s.batch_size) != s.batch_size or s.batch_size < 1):
            raise ValueError(f"batch_size must be a positive integer or None, got {s.batch_size!r}")
        if not s.learning_rate > 0:
            raise ValueError(f"learning_rate must be positive, got {s.learning_rate!r}")
        if not s.tolerance >= 0:
            raise ValueError(f"tolerance must be non-negative, got {s.tolerance!r}")
        if s.optimizer == "lbfgs" and s.batch_size is not None:
            raise ValueError(f"batch_size must be None for L-BFGS (it always uses the full batch), got {s.batch_size!r}")
        return s

    def to_dict(self) -> dict:
        """Return the settings as a JSON-serialisable dict."""
        d = dataclasses.asdict(self)
        d["hidden_sizes"] = list(self.hidden_sizes)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "PolicySettings":
        """Build settings from :meth:`to_dict`'s output (unknown keys are an error)."""
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - names
        if unknown:
            raise ValueError(f"unknown PolicySettings fields {sorted(unknown)}")
        return cls(**d)


# -- the loss -------------------------------------------------------------------------------------
def _weighted_sq(pred: torch.Tensor, target: torch.Tensor, precision: torch.Tensor) -> torch.Tensor:
    """Return ``(pred - target)ᵀ P (pred - target)`` per row, shape [N]."""
    d = pred - target
    return (d * torch.bmm(precision, d.unsqueeze(-1)).squeeze(-1)).sum(-1)


def precision_weighted_loss(
    policy: GaussianMLPPolicy,
    states: np.ndarray,
    target_means: np.ndarray,
    target_precisions: np.ndarray,
    sample_weight: np.ndarray | None = None,
) -> float:
    """Return the data term ``1/(2N) Σ_n w_n (μ^L(x_n) - μ_n)ᵀ Σ̂_n⁻¹ (μ^L(x_n) - μ_n)``.

    This is the mean term of the paper's KL (§4.3), without the weight decay.
    """
    X = torch.as_tensor(np.asarray(states, float), dtype=DTYPE)
    M = torch.as_tensor(np.asarray(target_means, float), dtype=DTYPE)
    P = torch.as_tensor(np.asarray(target_precisions, float), dtype=DTYPE)
    with torch.no_grad():
        q = _weighted_sq(policy.mean_tensor(X), M, P)
    w = np.ones(len(q)) if sample_weight is None else np.asarray(sample_weight, float)
    return float(0.5 * np.mean(w * q.numpy()))


def _l2(policy: GaussianMLPPolicy) -> torch.Tensor:
    return sum((p * p).sum() for p in policy.parameters())


# -- input checks ---------------------------------------------------------------------------------
def _finite(name: str, value, ndim: int, dtype=float) -> np.ndarray:
    arr = np.asarray(value, dtype=dtype)
    if arr.ndim != ndim:
        raise ValueError(f"{name} must have {ndim} dimensions, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} contains NaN or infinite values")
    return arr


def _index(name: str, value, n: int) -> np.ndarray:
    arr = np.asarray(value)
    if arr.shape != (n,):
        raise ValueError(f"{name} must have shape ({n},), got {arr.shape}")
    if arr.size and not np.issubdtype(arr.dtype, np.integer):
        if not np.all(np.isfinite(arr)) or np.any(arr != np.round(arr)):
            raise ValueError(f"{name} must hold integers")
    return arr.astype(int)


class FitRecord(NamedTuple):
    """What one call of :meth:`PolicyLearner.fit` did."""

    n_new: int
    n_samples: int
    n_epochs: int
    objective: float
    data_loss: float
    seconds: float
    stopped_early: bool


class PolicyLearner:
    """Fits a :class:`GaussianMLPPolicy` to the local controllers' pairs, accumulating them over calls.

    Parameters
    ----------
    horizon : int
        ``K``: the number of steps of ``Σ^L_k``; every ``step_index`` must lie in ``[0, K)``.
    settings : PolicySettings, optional

    Attributes
    ----------
    policy_ : GaussianMLPPolicy
        The trained policy (created on the first fit; later fits warm-start it).
    loss_history_ : ndarray [n_epochs_ + 1]
        Objective ``J`` on the training data before the last fit and after each of its epochs.
    time_history_ : ndarray [n_epochs_ + 1]
        Seconds since the start of the last fit's optimisation at each entry of ``loss_history_``.
    objective_, data_loss_ : float
        Final ``J`` and its data term after the last fit.
    n_epochs_ : int
        Epochs run by the last fit.
    n_samples_ : int
        Pairs trained on in the last fit (all accumulated pairs unless ``accumulate=False``).
    fit_seconds_ : float
        Wall time of the last fit's optimisation.
    history_ : list of FitRecord
        One record per fit.
    """

    def __init__(self, horizon: int, settings: PolicySettings | None = None):
        if int(horizon) != horizon or horizon < 1:
            raise ValueError(f"horizon must be a positive integer, got {horizon!r}")
        self.horizon = int(horizon)
        self.settings = PolicySettings() if settings is None else settings
        self._data: list[tuple[np.ndarray, ...]] = []

    # -- validation ------------------------------------------------------------------------------
    def _check(self, states, target_means, target_precisions, step_index, condition_index, sample_weight):
        X = _finite("states", states, 2)
        N, nx = X.shape
        if N == 0:
            raise ValueError("states must hold at least one sample")
        M = _finite("target_means", target_means, 2)
        if M.shape[0] != N:
            raise ValueError(f"target_means must have {N} rows like states, got shape {M.shape}")
        nu = M.shape[1]
        P = _finite("target_precisions", target_precisions, 3)
        if P.shape != (N, nu, nu):
            raise ValueError(f"target_precisions must have shape {(N, nu, nu)}, got {P.shape}")
        asym = np.abs(P - np.swapaxes(P, 1, 2)).max(axis=(1, 2))
        bad = np.flatnonzero(asym > 1e-8 * np.maximum(1.0, np.abs(P).max(axis=(1, 2))))
        if bad.size:
            raise ValueError(f"target_precisions[{bad[0]}] is not symmetric")
        P = 0.5 * (P + np.swapaxes(P, 1, 2))
        eig_min = np.linalg.eigvalsh(P).min(axis=1)
        bad = np.flatnonzero(eig_min <= 0)
        if bad.size:
            raise ValueError(
                f"target_precisions must be positive definite; target_precisions[{bad[0]}] "
                f"has eigenvalue {eig_min[bad[0]]:g}"
            )
        k = _index("step_index", step_index, N)
        if k.min() < 0 or k.max() >= self.horizon:
            raise ValueError(f"step_index must lie in [0, {self.horizon}), got values in [{k.min()}, {k.max()}]")
        c = None if condition_index is None else _index("condition_index", condition_index, N)
        w = np.ones(N) if sample_weight is None else _finite("sample_weight", sample_weight, 1)
        if w.shape != (N,):
            raise ValueError(f"sample_weight must have shape ({N},), got {w.shape}")
        if np.any(w < 0) or not w.sum() > 0:
            raise ValueError("sample_weight must be non-negative with a positive sum")
        if hasattr(self, "policy_") and (nx, nu) != (self.policy_.nx, self.policy_.nu):
            raise ValueError(
                f"states/target_means have (nx, nu) = {(nx, nu)}, the policy was fitted with "
                f"{(self.policy_.nx, self.policy_.nu)}"
            )
        return X, M, P, k, c, w

    # -- fitting ---------------------------------------------------------------------------------
    def fit(
        self,
        states: np.ndarray,
        target_means: np.ndarray,
        target_precisions: np.ndarray,
        step_index: np.ndarray,
        condition_index: np.ndarray | None = None,
        sample_weight: np.ndarray | None = None,
    ) -> "PolicyLearner":
        """Add one iteration's pairs, retrain the mean on all pairs, and set ``Σ^L`` from these ones.

        Parameters
        ----------
        states : array [N, nx]
            Network inputs ``x_k`` (the measured states; see :func:`targets_from_controllers`).
        target_means : array [N, nu]
            ``μ_k = F_k x_k + e_k`` of the local controller that produced the sample.
        target_precisions : array [N, nu, nu]
            ``Σ̂_k⁻¹`` of that controller, symmetric positive definite.
        step_index : int array [N]
            Step ``k`` of each sample, in ``[0, horizon)``.
        condition_index : int array [N], optional
            Condition of each sample; makes ``Σ^L_k`` the ``1/C`` average of eq. 22 exactly.
        sample_weight : array [N], optional
            Non-negative weights ``w_n`` folded into the precisions (GPS's ``pol_wt``).

        Returns
        -------
        self

        Notes
        -----
        ``Σ^L_k`` comes from this call's precisions only: eq. 22 uses the last iteration's
        controllers ``Σ̂^{I,c}``. Steps absent from this call keep their previous ``Σ^L_k``.
        The input standardisation is set on the first call and then frozen (GPS).
        """
        X, M, P, k, c, w = self._check(
            states, target_means, target_precisions, step_index, condition_index, sample_weight
        )
        s = self.settings
        sched = s.resolved_schedule()
        if not hasattr(self, "policy_"):
            self.policy_ = GaussianMLPPolicy(
                nx=X.shape[1],
                nu=M.shape[1],
                horizon=self.horizon,
                hidden_sizes=s.hidden_sizes,
                activation=s.activation,
                init=s.init,
                seed=s.seed,
                initial_variance=s.initial_variance,
            )
            # The minibatch order has its own stream, so it never touches torch's global RNG.
            self._generator = torch.Generator().manual_seed(s.seed + 1)
            self.history_: list[FitRecord] = []
        self.policy_.freeze_standardisation(X)

        # Σ^L_k from this iteration's controllers (SPEC §9 eq. 22).
        var, has = policy_variance_from_precisions(P, k, self.horizon, c, s.covariance_rule)
        new_var = self.policy_.variance.numpy().copy()
        new_var[has] = var[has]
        self.policy_.set_variance(new_var)

        if s.accumulate:
            self._data.append((X, M, P * w[:, None, None]))
        else:
            self._data = [(X, M, P * w[:, None, None])]
        Xa, Ma, Pa = (np.concatenate(parts) for parts in zip(*self._data))
        data = tuple(torch.as_tensor(a, dtype=DTYPE) for a in (Xa, Ma, Pa))

        threads = torch.get_num_threads()
        if s.num_threads is not None:
            torch.set_num_threads(int(s.num_threads))
        try:
            t0 = time.perf_counter()
            if sched.optimizer == "adam":
                history, stopped = self._train_adam(data, sched)
            else:
                history, stopped = self._train_lbfgs(data, sched)
            self.fit_seconds_ = time.perf_counter() - t0
        finally:
            torch.set_num_threads(threads)

        self.loss_history_ = np.asarray(history)
        self.time_history_ = np.asarray(self._clock) - self._clock[0]
        self.n_epochs_ = len(history) - 1
        self.n_samples_ = len(Xa)
        self.data_loss_ = precision_weighted_loss(self.policy_, Xa, Ma, Pa)
        self.objective_ = float(history[-1])
        self.history_.append(
            FitRecord(
                len(X), self.n_samples_, self.n_epochs_, self.objective_, self.data_loss_, self.fit_seconds_, stopped
            )
        )
        log.debug(
            "policy fit: %d pairs, %d epochs, J = %.6g, %.2f s",
            self.n_samples_, self.n_epochs_, self.objective_, self.fit_seconds_,
        )
        return self

    def _objective(self, data) -> torch.Tensor:
        X, M, P = data
        data_term = 0.5 * _weighted_sq(self.policy_.mean_tensor(X), M, P).mean()
        return data_term + 0.5 * self.settings.weight_decay * _l2(self.policy_)

    def _stop(self, history: list[float], sched: TrainingSchedule) -> bool:
        """Return whether the last ``patience`` epochs improved ``J`` by less than ``tolerance·|J|``."""
        if sched.tolerance <= 0 or len(history) <= sched.patience:
            return False
        return history[-1 - sched.patience] - history[-1] <= sched.tolerance * abs(history[-1])

    def _train_adam(self, data, sched: TrainingSchedule) -> tuple[list[float], bool]:
        X, M, P = data
        N = len(X)
        B = N if sched.batch_size is None else min(int(sched.batch_size), N)
        # Adam's coupled weight decay adds λζ to the gradient: the gradient of (λ/2)‖ζ‖² in J.
        params = list(self.policy_.parameters())
        try:  # the fused kernel saves about a fifth of each (overhead-bound) minibatch step
            opt = torch.optim.Adam(params, lr=sched.learning_rate, weight_decay=self.settings.weight_decay, fused=True)
        except (RuntimeError, TypeError):
            opt = torch.optim.Adam(params, lr=sched.learning_rate, weight_decay=self.settings.weight_decay)
        net = self.policy_
        history = [self._eval(data)]
        self._clock = [time.perf_counter()]
        # GPS reads shuffled data in sequential batches; reshuffle whenever a pass is used up.
        order = torch.randperm(N, generator=self._generator)
        pos = 0
        n_steps = sched.batches_per_epoch
        for _ in range(sched.epochs):
            for _ in range(n_steps):
                if B == N:
                    xb, mb, pb = X, M, P
                else:
                    if pos + B > N:
                        order = torch.randperm(N, generator=self._generator)
                        pos = 0
                    idx = order[pos : pos + B]
                    pos += B
                    xb, mb, pb = X[idx], M[idx], P[idx]
                opt.zero_grad(set_to_none=True)
                loss = 0.5 * _weighted_sq(net.mean_tensor(xb), mb, pb).mean()
                loss.backward()
                opt.step()
            history.append(self._eval(data))
            self._clock.append(time.perf_counter())
            if not np.isfinite(history[-1]):
                raise FloatingPointError("Adam produced a non-finite objective; lower learning_rate")
            if self._stop(history, sched):
                return history, True
        return history, False

    def _train_lbfgs(self, data, sched: TrainingSchedule) -> tuple[list[float], bool]:
        opt = torch.optim.LBFGS(
            self.policy_.parameters(),
            lr=sched.learning_rate,
            max_iter=sched.batches_per_epoch,
            history_size=100,
            line_search_fn="strong_wolfe",
            tolerance_grad=1e-12,
            tolerance_change=1e-15,
        )

        def closure():
            opt.zero_grad(set_to_none=True)
            loss = self._objective(data)
            loss.backward()
            return loss

        history = [self._eval(data)]
        self._clock = [time.perf_counter()]
        for _ in range(sched.epochs):
            opt.step(closure)
            history.append(self._eval(data))
            self._clock.append(time.perf_counter())
            if not np.isfinite(history[-1]):
                raise FloatingPointError("L-BFGS produced a non-finite objective")
            if self._stop(history, sched):
                return history, True
        return history, False

    def _eval(self, data) -> float:
        with torch.no_grad():
            return float(self._objective(data))

    # -- use -------------------------------------------------------------------------------------
    def predict(self, states: np.ndarray) -> np.ndarray:
        """Return the policy mean ``μ^L(states)``, ``[..., nx] → [..., nu]``."""
        if not hasattr(self, "policy_"):
            raise RuntimeError("PolicyLearner is not fitted yet; call fit first")
        return self.policy_.mean(states)

    def training_data(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Return the pairs the next fit trains on (besides its own): ``(states, means, weighted precisions)``."""
        if not self._data:
            raise RuntimeError("PolicyLearner has no data yet; call fit first")
        return tuple(np.concatenate(parts) for parts in zip(*self._data))

    def reset_data(self) -> None:
        """Forget the accumulated pairs (the policy and its frozen standardisation stay)."""
        self._data = []
