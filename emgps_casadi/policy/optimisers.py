"""The two optimisers of the global policy's fit: minibatch Adam and full-batch L-BFGS (SPEC §9).

Each runs one fit of a :class:`~emgps_casadi.policy.network.GaussianMLPPolicy` on the full
batch ``data = (X, M, P)`` under a :class:`~emgps_casadi.policy.schedules.TrainingSchedule`
and returns ``(history, clock, stopped)``: ``J`` before the fit and after each epoch, the
``time.perf_counter()`` of each entry, and whether early stopping ended it. Given a
:class:`Validation`, the held-out loss stops the fit and it ends at its best epoch.
"""

from __future__ import annotations

import time

import numpy as np
import torch

from .loss import objective, weighted_sq
from .network import GaussianMLPPolicy
from .schedules import TrainingSchedule, stop_early


def _value(policy: GaussianMLPPolicy, data, weight_decay: float) -> float:
    with torch.no_grad():
        return float(objective(policy, data, weight_decay))


class Validation:
    """The held-out pairs ``(X, M, P)`` that stop a fit, and the best epoch seen on them."""

    def __init__(self, data, sched: TrainingSchedule, patience: int):
        self.data, self.sched, self.patience = data, sched, int(patience)
        self.best, self.best_state, self.stale = np.inf, None, 0
        self.history: list[float] = []

    def loss(self, policy: GaussianMLPPolicy) -> float:
        X, M, P = self.data
        with torch.no_grad():
            return float(0.5 * weighted_sq(policy.mean_tensor(X), M, P).mean())

    def stop(self, policy: GaussianMLPPolicy) -> bool:
        """Record this epoch's held-out loss; return whether the fit should end (the best epoch restored)."""
        v = self.loss(policy)
        self.history.append(v)
        gained = v < self.best - self.sched.tolerance * abs(self.best)
        if v < self.best:  # even a gain below the tolerance moves the best epoch
            self.best = v
            self.best_state = {k: t.detach().clone() for k, t in policy.state_dict().items()}
        if gained:
            self.stale = 0
            return False
        self.stale += 1
        if self.stale < self.patience:
            return False
        self.restore(policy)
        return True

    def restore(self, policy: GaussianMLPPolicy) -> None:
        if self.best_state is not None:
            policy.load_state_dict(self.best_state)


def _epochs(step, policy, data, sched: TrainingSchedule, weight_decay: float, name: str,
            validation: Validation | None = None):
    """Run ``step()`` once per epoch, recording ``J`` and the clock; stop early by the schedule
    (with ``validation``: on the held-out loss, ending at the best epoch)."""
    history = [_value(policy, data, weight_decay)]
    clock = [time.perf_counter()]
    if validation is not None:
        validation.stop(policy)  # the start is the first candidate: a fit never ends worse than it began
    for _ in range(sched.epochs):
        step()
        history.append(_value(policy, data, weight_decay))
        clock.append(time.perf_counter())
        if not np.isfinite(history[-1]):
            raise FloatingPointError(f"{name} produced a non-finite objective; lower learning_rate")
        if validation is not None:
            if validation.stop(policy):
                history[-1] = _value(policy, data, weight_decay)  # J at the epoch it returned to
                return history, clock, True
        elif stop_early(history, sched):
            return history, clock, True
    if validation is not None:
        validation.restore(policy)
        history[-1] = _value(policy, data, weight_decay)
    return history, clock, False


def train_adam(policy: GaussianMLPPolicy, data, sched: TrainingSchedule, weight_decay: float,
               generator: torch.Generator, validation: Validation | None = None):
    """Fit by Adam on minibatches of ``sched.batch_size`` (GPS's optimiser; the paper's schedule).

    Adam's coupled weight decay adds ``λζ`` to the gradient: the gradient of ``(λ/2)‖ζ‖²`` in
    ``J``. ``generator`` draws the minibatch order, so torch's global RNG is never touched.
    """
    X, M, P = data
    N = len(X)
    B = N if sched.batch_size is None else min(int(sched.batch_size), N)
    params = list(policy.parameters())
    try:  # the fused kernel saves about a fifth of each (overhead-bound) minibatch step
        opt = torch.optim.Adam(params, lr=sched.learning_rate, weight_decay=weight_decay, fused=True)
    except (RuntimeError, TypeError):
        opt = torch.optim.Adam(params, lr=sched.learning_rate, weight_decay=weight_decay)
    # GPS reads shuffled data in sequential batches; reshuffle whenever a pass is used up.
    state = {"order": torch.randperm(N, generator=generator), "pos": 0}

    def epoch():
        for _ in range(sched.batches_per_epoch):
            if B == N:
                xb, mb, pb = X, M, P
            else:
                if state["pos"] + B > N:
                    state["order"], state["pos"] = torch.randperm(N, generator=generator), 0
                idx = state["order"][state["pos"] : state["pos"] + B]
                state["pos"] += B
                xb, mb, pb = X[idx], M[idx], P[idx]
            opt.zero_grad(set_to_none=True)
            loss = 0.5 * weighted_sq(policy.mean_tensor(xb), mb, pb).mean()
            loss.backward()
            opt.step()

    return _epochs(epoch, policy, data, sched, weight_decay, "Adam", validation)


def train_lbfgs(policy: GaussianMLPPolicy, data, sched: TrainingSchedule, weight_decay: float,
                validation: Validation | None = None):
    """Fit by full-batch L-BFGS with a strong-Wolfe line search, ``batches_per_epoch`` iterations an epoch."""
    opt = torch.optim.LBFGS(
        policy.parameters(),
        lr=sched.learning_rate,
        max_iter=sched.batches_per_epoch,
        # a short memory: the two-loop recursion is Python-level torch code, and with 100 pairs
        # it took 2/3 of each step for no better fit (measured on 600 point-mass pairs: 3.2 s →
        # 1.2 s, J 0.794 → 0.819, held-out loss 1.37 → 1.35; 10 pairs needed more epochs)
        history_size=20,
        line_search_fn="strong_wolfe",
        tolerance_grad=1e-12,
        tolerance_change=1e-15,
    )

    def closure():
        opt.zero_grad(set_to_none=True)
        loss = objective(policy, data, weight_decay)
        loss.backward()
        return loss

    return _epochs(lambda: opt.step(closure), policy, data, sched, weight_decay, "L-BFGS", validation)
