"""The variational-Bayes Gaussian-mixture prior over dynamics tuples (SPEC §2.1).

GPS's ``DynamicsPriorGMM`` with scikit-learn's ``BayesianGaussianMixture``: a mixture fitted
to the tuples ``[x_k, u_k, x_{k+1}, y_k]`` of all time steps of a buffer of recent iterations,
warm-started between fits, light components dropped; at each step the clusters are weighted
by the mean responsibility of that step's points (``reference/gps-codebase-notes.md`` §2).
"""

from __future__ import annotations

import logging
import warnings
from collections import deque
from typing import NamedTuple

import numpy as np
from sklearn.exceptions import ConvergenceWarning
from sklearn.mixture import BayesianGaussianMixture
from threadpoolctl import threadpool_limits

from ..errors import UsageError, finite_array

log = logging.getLogger(__name__)

_MIN_STD = 1e-3
"""Floor on the per-dimension scale used to standardise the tuples: constant dimensions
(zero spread) made GPS's prior NaN (cbfinn/gps#24, fixed there with the same floor)."""


class PriorMoments(NamedTuple):
    """Per-step NIW prior moments from the mixture (SPEC §2.1)."""

    mean: np.ndarray
    """[K, D]: ``ω0_k = Σ_f w_kf ω_f``."""
    cov: np.ndarray
    """[K, D, D]: ``Λ0_k = Σ_f w_kf (Λ_f + (ω_f - ω0_k)(ω_f - ω0_k)ᵀ)``."""
    weights: np.ndarray
    """[K, F]: the cluster weights ``w_kf`` of each step (each row sums to one)."""


class GMMPrior:
    """A VB-GMM prior over dynamics tuples, refitted on a buffer of recent iterations.

    Follows scikit-learn's estimator conventions: hyper-parameters in ``__init__``,
    :meth:`fit` returns ``self``, fitted attributes end in ``_``.

    Parameters
    ----------
    max_clusters : int
        Most components; the actual number is ``min(max_clusters, points // min_samples_per_cluster)``
        (at least 1), as in GPS.
    min_samples_per_cluster : int
    min_weight : float
        Components whose mixture weight is below this are dropped (the authors: 0.02).
    buffer_length : int
        Number of :meth:`fit` calls (iterations) whose tuples are kept and fitted together.
    max_iter, tol, mean_precision_prior
        Passed to ``BayesianGaussianMixture`` (the authors: 100, 1e-5, 1e-2).
    weight_concentration_prior_type : str
        ``"dirichlet_distribution"`` (SPEC §2.1: a Dirichlet weight prior) or ``"dirichlet_process"``.
    seed : int or None

    Attributes
    ----------
    means_ : array [F, D]
        Means ``ω_f`` of the kept components, in the units of the data.
    covariances_ : array [F, D, D]
        Covariances ``Λ_f`` of the kept components.
    weights_ : array [F]
        Renormalised weights of the kept components.
    n_points_ : int
        Number of tuples in the last fit.
    converged_ : bool
    n_iter_ : int
    buffer_ : deque of arrays [N, K, D]

    Notes
    -----
    The tuples are standardised (per dimension, with the statistics of the current buffer)
    before fitting, so ``covariance_prior = I`` means the same thing for every dimension,
    whatever its units; results are mapped back to the data's units.
    """

    def __init__(
        self,
        max_clusters: int = 20,
        min_samples_per_cluster: int = 40,
        min_weight: float = 0.02,
        buffer_length: int = 5,
        max_iter: int = 100,
        tol: float = 1e-5,
        mean_precision_prior: float = 1e-2,
        weight_concentration_prior_type: str = "dirichlet_distribution",
        seed: int | None = 0,
    ):
        self.max_clusters = max_clusters
        self.min_samples_per_cluster = min_samples_per_cluster
        self.min_weight = min_weight
        self.buffer_length = buffer_length
        self.max_iter = max_iter
        self.tol = tol
        self.mean_precision_prior = mean_precision_prior
        self.weight_concentration_prior_type = weight_concentration_prior_type
        self.seed = seed
        self.buffer_: deque = deque(maxlen=buffer_length)
        self._gmm: BayesianGaussianMixture | None = None

    @classmethod
    def from_settings(cls, settings) -> "GMMPrior":
        """Return a prior configured by a :class:`~emgps_casadi.dynamics.DynamicsSettings`."""
        return cls(
            max_clusters=settings.gmm_max_clusters,
            min_samples_per_cluster=settings.gmm_min_samples_per_cluster,
            min_weight=settings.gmm_min_weight,
            buffer_length=settings.buffer_length,
            max_iter=settings.gmm_max_iter,
            tol=settings.gmm_tol,
            mean_precision_prior=settings.gmm_mean_precision_prior,
            seed=settings.seed,
        )

    @property
    def is_fitted(self) -> bool:
        """Whether :meth:`fit` has run."""
        return self._gmm is not None

    @property
    def dim(self) -> int:
        """Tuple dimension ``D`` of the fitted mixture."""
        self._check_fitted()
        return self.means_.shape[1]

    def _check_fitted(self) -> None:
        if self._gmm is None:
            raise RuntimeError("GMMPrior is not fitted: call fit(tuples) first")

    def fit(self, tuples) -> "GMMPrior":
        """Add one iteration's tuples to the buffer and refit the mixture on the whole buffer.

        Parameters
        ----------
        tuples : array [N, K, D] (or [P, D])
            The tuples ``[x_k, u_k, x_{k+1}, y_k]`` of ``N`` rollouts at ``K`` steps.

        Returns
        -------
        self
        """
        tuples = finite_array("tuples", tuples)
        if tuples.ndim == 2:
            tuples = tuples[None]
        if tuples.ndim != 3 or tuples.shape[0] * tuples.shape[1] == 0:
            raise UsageError(f"tuples must have shape (N, K, D) with N, K >= 1, got {tuples.shape}")
        if self.buffer_ and self.buffer_[-1].shape[-1] != tuples.shape[-1]:
            raise UsageError(
                f"tuple dimension changed from {self.buffer_[-1].shape[-1]} to {tuples.shape[-1]}; "
                "use a new GMMPrior for a new problem"
            )
        if self.buffer_.maxlen != self.buffer_length:
            self.buffer_ = deque(self.buffer_, maxlen=self.buffer_length)
        self.buffer_.append(tuples)
        X = np.concatenate([b.reshape(-1, b.shape[-1]) for b in self.buffer_])
        D = X.shape[1]
        self._shift = X.mean(axis=0)
        self._scale = np.maximum(X.std(axis=0), _MIN_STD * max(1.0, float(np.max(X.std(axis=0)))))
        Z = (X - self._shift) / self._scale
        n_comp = int(max(1, min(self.max_clusters, X.shape[0] // self.min_samples_per_cluster)))
        if self._gmm is None or self._gmm.n_components != n_comp or self._gmm.means_.shape[1] != D:
            # Warm start needs an unchanged number of components (as in GPS); else start afresh.
            self._gmm = BayesianGaussianMixture(
                n_components=n_comp,
                covariance_type="full",
                weight_concentration_prior_type=self.weight_concentration_prior_type,
                mean_precision_prior=self.mean_precision_prior,
                covariance_prior=np.eye(D),
                max_iter=self.max_iter,
                tol=self.tol,
                warm_start=True,
                random_state=self.seed,
            )
        # The mixture's matrices are tiny (D ≈ 11): threaded BLAS only adds synchronisation,
        # which made each fit up to 5x slower on a loaded 2-core machine.
        with warnings.catch_warnings(), threadpool_limits(limits=1, user_api="blas"):
            # 100 VB iterations often stop short of tol; the prior only needs a rough mixture.
            warnings.simplefilter("ignore", ConvergenceWarning)
            self._gmm.fit(Z)
        g = self._gmm
        self.converged_ = bool(g.converged_)
        self.n_iter_ = int(g.n_iter_)
        self.n_points_ = int(X.shape[0])
        if not self.converged_:
            log.debug("GMM prior stopped after %d iterations without converging", self.n_iter_)
        keep = g.weights_ >= self.min_weight
        self.events_ = []  # what this mixture and the last per_step fell back on, one line each
        if not np.any(keep):
            keep = g.weights_ == g.weights_.max()
            self.events_.append(f"no component reached min_weight = {self.min_weight:g} (largest "
                                f"{g.weights_.max():.3g}); kept the heaviest only")
        self._keep = np.flatnonzero(keep)
        w = g.weights_[self._keep]
        self.weights_ = w / w.sum()
        self.means_ = self._shift + g.means_[self._keep] * self._scale
        self.covariances_ = g.covariances_[self._keep] * np.outer(self._scale, self._scale)
        return self

    update = fit
    """Alias of :meth:`fit` (GPS's name: ``prior.update(samples)``)."""

    def _responsibilities(self, points) -> np.ndarray:
        """Return the responsibilities of the kept components, shape [M, F] (rows unnormalised)."""
        self._check_fitted()
        points = np.asarray(points, dtype=float)
        if points.ndim != 2 or points.shape[1] != self.dim:
            raise UsageError(f"points must have shape (M, {self.dim}), got {points.shape}")
        with threadpool_limits(limits=1, user_api="blas"):
            return self._gmm.predict_proba((points - self._shift) / self._scale)[:, self._keep]

    def _normalise(self, resp_mean: np.ndarray) -> np.ndarray:
        total = resp_mean.sum()
        # Points owned only by dropped components fall back to the global weights.
        return self.weights_.copy() if not total > 1e-12 else resp_mean / total

    def _mix(self, w: np.ndarray):
        mean = w @ self.means_
        d = self.means_ - mean
        cov = np.einsum("f,fij->ij", w, self.covariances_) + np.einsum("f,fi,fj->ij", w, d, d)
        return mean, 0.5 * (cov + cov.T)

    def cluster_weights(self, points) -> np.ndarray:
        """Return the mean responsibility of the kept components over ``points`` (sums to one).

        Parameters
        ----------
        points : array [M, D]

        Returns
        -------
        array [F]
        """
        return self._normalise(self._responsibilities(points).mean(axis=0))

    def moments(self, points) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Return ``(ω0, Λ0, w)`` of the mixture weighted by ``points``' responsibilities (SPEC §2.1)."""
        w = self.cluster_weights(points)
        return (*self._mix(w), w)

    def per_step(self, tuples) -> PriorMoments:
        """Return the prior moments of every time step of ``tuples``.

        Parameters
        ----------
        tuples : array [M, K, D]
            The current iteration's tuples; step ``k``'s prior is weighted by the
            responsibilities of ``tuples[:, k]``.

        Returns
        -------
        PriorMoments
            ``mean [K, D]``, ``cov [K, D, D]``, ``weights [K, F]``.
        """
        tuples = np.asarray(tuples, dtype=float)
        if tuples.ndim != 3:
            raise UsageError(f"tuples must have shape (M, K, D), got {tuples.shape}")
        M, K, D = tuples.shape
        resp = self._responsibilities(tuples.reshape(M * K, D)).reshape(M, K, -1).mean(axis=0)
        weights = np.stack([self._normalise(r) for r in resp])
        orphaned = [k for k, r in enumerate(resp) if not r.sum() > 1e-12]
        self.events_ = [e for e in getattr(self, "events_", []) if not e.startswith("steps ")]
        if orphaned:
            self.events_.append(f"steps {orphaned}: their points belong only to dropped components; used the "
                                "mixture's global weights")
        mixed = [self._mix(w) for w in weights]
        return PriorMoments(mean=np.stack([m for m, _ in mixed]), cov=np.stack([c for _, c in mixed]), weights=weights)
