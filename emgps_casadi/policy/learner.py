"""Supervised learning of the global policy from the local controllers: the guided step (SPEC §9, paper §4.3).

:class:`PolicyLearner` accumulates the local controllers' pairs over the EM iterations,
warm-starts the network, fits its mean to the precision-weighted objective of :mod:`.loss`
with an optimiser of :mod:`.optimisers` under a schedule of :mod:`.schedules`, and sets the
covariance by the closed form of eq. 22 (:mod:`.covariance`).
"""

from __future__ import annotations

import logging
import time
import zlib
from typing import NamedTuple

import numpy as np
import torch

from .covariance import policy_variance_from_precisions
from .loss import precision_weighted_loss
from .network import DTYPE, GaussianMLPPolicy
from .optimisers import Validation, train_adam, train_lbfgs
from .settings import PolicySettings
from ..errors import UsageError, finite_array

log = logging.getLogger(__name__)

MIN_VALIDATION_ROLLOUTS = 10
"""Rollouts a fit needs before it holds any out (``PolicySettings.validation_fraction``): with
fewer, one or two held-out rollouts would decide the fit."""


def rollout_groups(step_index: np.ndarray) -> np.ndarray:
    """Return the rollout of each pair, int [N]: pairs come rollout by rollout, steps ascending
    (:func:`~emgps_casadi.policy.targets_from_controllers`), so a new one starts where ``k`` does not rise."""
    k = np.asarray(step_index)
    return np.concatenate([[0], np.cumsum(np.diff(k) <= 0)]) if k.size else np.zeros(0, int)


# -- input checks ---------------------------------------------------------------------------------
def _index(name: str, value, n: int) -> np.ndarray:
    arr = finite_array(name, value, shape=(n,), dtype=None)
    if arr.size and not np.issubdtype(arr.dtype, np.integer) and np.any(arr != np.round(arr)):
        raise UsageError(f"{name}: must hold integers")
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
    validation_loss: float | None = None
    """The held-out rollouts' precision-weighted loss at the epoch the fit ended on (``None``: none held out)."""
    n_validation: int = 0
    """Pairs held out of this fit."""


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
        Pairs trained on in the last fit (all accumulated pairs unless ``accumulate=False``), less
        the held-out ones (``validation_fraction``).
    fit_seconds_ : float
        Wall time of the last fit's optimisation.
    history_ : list of FitRecord
        One record per fit.
    """

    def __init__(self, horizon: int, settings: PolicySettings | None = None):
        if int(horizon) != horizon or horizon < 1:
            raise UsageError(f"horizon must be a positive integer, got {horizon!r}")
        self.horizon = int(horizon)
        self.settings = PolicySettings() if settings is None else settings
        # One (states, step_index, means, weighted precisions) per fit: raw observations and
        # steps, so every fit rebuilds the network inputs with the policy's own features().
        self._data: list[tuple[np.ndarray, ...]] = []

    # -- validation ------------------------------------------------------------------------------
    def _check(self, states, target_means, target_precisions, step_index, condition_index, sample_weight):
        X = finite_array("states", states, ndim=2)
        N, nx = X.shape
        if N == 0:
            raise UsageError("states must hold at least one sample")
        M = finite_array("target_means", target_means, ndim=2)
        if M.shape[0] != N:
            raise UsageError(f"target_means must have {N} rows like states, got shape {M.shape}")
        nu = M.shape[1]
        P = finite_array("target_precisions", target_precisions, ndim=3)
        if P.shape != (N, nu, nu):
            raise UsageError(f"target_precisions must have shape {(N, nu, nu)}, got {P.shape}")
        asym = np.abs(P - np.swapaxes(P, 1, 2)).max(axis=(1, 2))
        bad = np.flatnonzero(asym > 1e-8 * np.maximum(1.0, np.abs(P).max(axis=(1, 2))))
        if bad.size:
            raise UsageError(f"target_precisions[{bad[0]}] is not symmetric")
        P = 0.5 * (P + np.swapaxes(P, 1, 2))
        eig_min = np.linalg.eigvalsh(P).min(axis=1)
        bad = np.flatnonzero(eig_min <= 0)
        if bad.size:
            raise UsageError(
                f"target_precisions must be positive definite; target_precisions[{bad[0]}] "
                f"has eigenvalue {eig_min[bad[0]]:g}"
            )
        k = _index("step_index", step_index, N)
        if k.min() < 0 or k.max() >= self.horizon:
            raise UsageError(f"step_index must lie in [0, {self.horizon}), got values in [{k.min()}, {k.max()}]")
        c = None if condition_index is None else _index("condition_index", condition_index, N)
        w = np.ones(N) if sample_weight is None else finite_array("sample_weight", sample_weight, ndim=1)
        if w.shape != (N,):
            raise UsageError(f"sample_weight must have shape ({N},), got {w.shape}")
        if np.any(w < 0) or not w.sum() > 0:
            raise UsageError("sample_weight must be non-negative with a positive sum")
        if hasattr(self, "policy_") and (nx, nu) != (self.policy_.nx, self.policy_.nu):
            raise UsageError(
                f"states/target_means have (nx, nu) = {(nx, nu)}, the policy was fitted with "
                f"{(self.policy_.nx, self.policy_.nu)}"
            )
        return X, M, P, k, c, w

    def _held_out(self, states: np.ndarray, step_index: np.ndarray) -> np.ndarray:
        """Which of a fit's new pairs are held out: whole rollouts, ``validation_fraction`` of them (bool [N])."""
        groups = rollout_groups(step_index)
        n = int(groups.max()) + 1 if groups.size else 0
        n_val = int(round(self.settings.validation_fraction * n))
        if n < MIN_VALIDATION_ROLLOUTS or n_val == 0 or self.settings.resolved_schedule().tolerance == 0:
            return np.zeros(len(groups), bool)
        # its own stream, fixed by the seed and the pairs themselves: a resumed run, whose learner has
        # not seen the earlier fits, holds out the same rollouts as the uninterrupted one
        digest = zlib.crc32(np.ascontiguousarray(states, dtype=np.float64).tobytes())
        rng = np.random.default_rng([self.settings.seed, digest])
        return np.isin(groups, rng.choice(n, n_val, replace=False))

    def warm_start(self, policy: GaussianMLPPolicy) -> "PolicyLearner":
        """Continue from a trained ``policy`` (e.g. one loaded to resume a run): the next fit starts from it.

        Its input standardisation stays as saved; pairs accumulated before are not restored.
        Its ``step_input`` must match the settings'.
        """
        if policy.horizon != self.horizon:
            raise UsageError(f"policy has horizon {policy.horizon}, the learner {self.horizon}")
        if policy.step_input != self.settings.step_input:
            raise UsageError(
                f"policy has step_input={policy.step_input}, the learner's settings step_input="
                f"{self.settings.step_input}"
            )
        self.policy_ = policy
        self._generator = torch.Generator().manual_seed(self.settings.seed + 1)
        self.history_ = []
        return self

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
            Policy inputs ``x_k`` (the measured states; see :func:`targets_from_controllers`).
            With ``settings.step_input`` the network trains on ``policy.features(states, step_index)``.
        target_means : array [N, nu]
            ``μ_k = F_k x_k + e_k`` of the local controller that produced the sample.
        target_precisions : array [N, nu, nu]
            ``Σ̂_k⁻¹`` of that controller, symmetric positive definite.
        step_index : int array [N]
            Step ``k`` of each sample, in ``[0, horizon)``: selects ``Σ^L_k``, and is a network
            input when ``settings.step_input``.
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
                step_input=s.step_input,
            )
            # The minibatch order has its own stream, so it never touches torch's global RNG.
            self._generator = torch.Generator().manual_seed(s.seed + 1)
            self.history_: list[FitRecord] = []
        self.policy_.freeze_standardisation(self.policy_.features(X, k))

        # Σ^L_k from this iteration's controllers (SPEC §9 eq. 22).
        var, has = policy_variance_from_precisions(P, k, self.horizon, c, s.covariance_rule)
        new_var = self.policy_.variance.numpy().copy()
        new_var[has] = var[has]
        self.policy_.set_variance(new_var)

        part = (X, k, M, P * w[:, None, None], self._held_out(X, k))
        self._data = self._data + [part] if s.accumulate else [part]
        Xa, ka, Ma, Pa, va = (np.concatenate(parts) for parts in zip(*self._data))
        Za = self.policy_.features(Xa, ka)
        tensors = tuple(torch.as_tensor(a, dtype=DTYPE) for a in (Za, Ma, Pa))
        data = tuple(t[torch.as_tensor(~va)] for t in tensors)
        validation = Validation(tuple(t[torch.as_tensor(va)] for t in tensors), sched, s.validation_patience) if va.any() else None

        threads = torch.get_num_threads()
        if s.num_threads is not None:
            torch.set_num_threads(int(s.num_threads))
        try:
            t0 = time.perf_counter()
            if sched.optimizer == "adam":
                history, clock, stopped = train_adam(self.policy_, data, sched, s.weight_decay, self._generator,
                                                     validation)
            else:
                history, clock, stopped = train_lbfgs(self.policy_, data, sched, s.weight_decay, validation)
            self.fit_seconds_ = time.perf_counter() - t0
        finally:
            torch.set_num_threads(threads)

        self.loss_history_ = np.asarray(history)
        self.time_history_ = np.asarray(clock) - clock[0]
        self.n_epochs_ = len(history) - 1
        self.n_samples_ = int((~va).sum())
        self.data_loss_ = precision_weighted_loss(self.policy_, Xa[~va], Ma[~va], Pa[~va], step_index=ka[~va])
        self.objective_ = float(history[-1])
        self.validation_loss_ = validation.loss(self.policy_) if validation is not None else None
        self.history_.append(
            FitRecord(
                len(X), self.n_samples_, self.n_epochs_, self.objective_, self.data_loss_, self.fit_seconds_, stopped,
                self.validation_loss_, int(va.sum()),
            )
        )
        log.debug(
            "policy fit: %d pairs, %d epochs, J = %.6g, %.2f s",
            self.n_samples_, self.n_epochs_, self.objective_, self.fit_seconds_,
        )
        return self

    # -- use -------------------------------------------------------------------------------------
    def predict(self, states: np.ndarray, step_index=None) -> np.ndarray:
        """Return the policy mean ``μ^L(states)``, ``[..., nx] → [..., nu]``.

        ``step_index`` (broadcastable to ``states.shape[:-1]``) is required when
        ``settings.step_input`` and ignored otherwise.
        """
        if not hasattr(self, "policy_"):
            raise RuntimeError("PolicyLearner is not fitted yet; call fit first")
        return self.policy_.mean(states, step_index)

    def training_data(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Return the pairs the next fit trains on (besides its own): ``(states, means, weighted precisions)``.

        ``states`` are observations ``[N, nx]``; their steps are :meth:`training_step_index`.
        """
        if not self._data:
            raise RuntimeError("PolicyLearner has no data yet; call fit first")
        X, _, M, P, held = (np.concatenate(parts) for parts in zip(*self._data))
        return X[~held], M[~held], P[~held]

    def training_step_index(self) -> np.ndarray:
        """Return the step ``k`` of each pair of :meth:`training_data`, int [N]."""
        if not self._data:
            raise RuntimeError("PolicyLearner has no data yet; call fit first")
        return np.concatenate([part[1][~part[4]] for part in self._data])

    def reset_data(self) -> None:
        """Forget the accumulated pairs (the policy and its frozen standardisation stay)."""
        self._data = []
