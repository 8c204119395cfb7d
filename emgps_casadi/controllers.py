"""Time-varying linear-Gaussian controllers (SPEC §3).

``u_k = F_k x_k + e_k + U_kᵀ η_k`` with ``η_k ~ N(0, I)`` and ``Σ_k = U_kᵀ U_k``, where ``U_k``
(``chol[k]``) is the upper-triangular Cholesky factor with a positive diagonal. The triangular
factor makes the parameterisation unique (SPEC §3 [fill]); any other square root is not.

The flat parameter vector used by the symbolic graphs and the M-step is
``θ = col(θ_1 .. θ_K)`` with ``θ_k = (vec F_k, e_k, vech U_k)``:

- ``vec F_k`` stacks the *columns* of ``F_k`` (``F_k.reshape(-1, order="F")``),
- ``vech U_k`` lists the upper-triangular entries row by row (``U_k[np.triu_indices(nu)]``).

:func:`theta_step_layout` gives the slices, so numeric and symbolic code share one layout; the
conversions ``θ ↔ (F, e, U)`` are :meth:`LinearGaussianController.to_theta` /
:meth:`~LinearGaussianController.from_theta` (NumPy) and :func:`theta_step_sx` (casadi), and
the positions of ``σ = col_k vech U_k`` in ``θ`` are :meth:`ControllerThetaLayout.sigma_index`.

A system's starting controllers live with the system (``emgps_casadi.envs.pointmass``, and the
task protocol's :meth:`~emgps_casadi.tasks.System.initial_controller`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple, Sequence

import numpy as np

from .files import save_npz
from .numerics import floor_eigenvalues
from .errors import NumericalError, UsageError, check_positive, finite_array


class ControllerThetaLayout(NamedTuple):
    """Index layout of one step's controller parameters ``θ_k`` inside the flat vector (SPEC §3)."""

    nx: int
    nu: int
    F: slice
    e: slice
    chol: slice
    size: int
    triu_rows: np.ndarray
    triu_cols: np.ndarray
    diag_positions: np.ndarray
    """Positions (within ``θ_k``) of the Cholesky diagonal entries, for bounds and floors."""

    def positions(self, K: int, within) -> np.ndarray:
        """Return the positions in ``θ = col(θ_1..θ_K)`` of the entries ``within`` each ``θ_k``, time-major."""
        return (np.arange(K)[:, None] * self.size + np.arange(self.size)[within][None, :]).reshape(-1)

    def sigma_index(self, K: int) -> np.ndarray:
        """Return the positions of ``σ = col_k vech U_k`` in ``θ`` [K·nu(nu+1)/2] (SPEC §7)."""
        return self.positions(K, self.chol)

    def chol_diag_index(self, K: int) -> np.ndarray:
        """Return the positions of the Cholesky diagonals ``diag U_k`` (all k) in ``θ`` [K·nu]."""
        return self.positions(K, self.diag_positions)


def theta_step_layout(nx: int, nu: int) -> ControllerThetaLayout:
    """Return the slices of ``vec F_k``, ``e_k`` and ``vech U_k`` inside one step's ``θ_k``."""
    n_f, n_c = nu * nx, nu * (nu + 1) // 2
    rows, cols = np.triu_indices(nu)
    diag = n_f + nu + np.flatnonzero(rows == cols)
    return ControllerThetaLayout(
        nx=nx,
        nu=nu,
        F=slice(0, n_f),
        e=slice(n_f, n_f + nu),
        chol=slice(n_f + nu, n_f + nu + n_c),
        size=n_f + nu + n_c,
        triu_rows=rows,
        triu_cols=cols,
        diag_positions=diag,
    )


def theta_step_sx(theta_k, nx: int, nu: int):
    """Return ``(F_k, e_k, U_k)`` as casadi SX from one step's ``θ_k`` (the symbolic :meth:`~LinearGaussianController.from_theta`)."""
    import casadi as ca  # only the symbolic graphs need casadi; keep this module NumPy-only to import

    lay = theta_step_layout(nx, nu)
    F = ca.reshape(theta_k[lay.F], nu, nx)  # vec F is column-major, as casadi's reshape
    U = ca.SX.zeros(nu, nu)
    for i, (r, c) in enumerate(zip(lay.triu_rows, lay.triu_cols)):
        U[int(r), int(c)] = theta_k[lay.chol.start + i]
    return F, theta_k[lay.e], U


@dataclass(frozen=True)
class LinearGaussianController:
    """A time-varying linear-Gaussian controller ``N(F_k x + e_k, cholᵀ_k chol_k)``.

    Parameters
    ----------
    F : array [K, nu, nx]
        Feedback gains.
    e : array [K, nu]
        Feed-forward terms.
    chol : array [K, nu, nu]
        Upper-triangular Cholesky factors ``U_k`` of the covariances, ``Σ_k = U_kᵀ U_k``,
        with a strictly positive diagonal.
    """

    F: np.ndarray
    e: np.ndarray
    chol: np.ndarray

    def __post_init__(self):
        F = finite_array("F", self.F, ndim=3)
        e = finite_array("e", self.e, ndim=2)
        chol = finite_array("chol", self.chol, ndim=3)
        K, nu, nx = F.shape
        if e.shape != (K, nu):
            raise UsageError(f"e must have shape (K, nu) = {(K, nu)} to match F {F.shape}, got {e.shape}")
        if chol.shape != (K, nu, nu):
            raise UsageError(f"chol must have shape (K, nu, nu) = {(K, nu, nu)}, got {chol.shape}")
        if np.any(np.tril(chol, -1) != 0.0):
            raise UsageError("chol must be upper-triangular (Σ_k = chol_kᵀ chol_k); found entries below the diagonal")
        diag = np.diagonal(chol, axis1=1, axis2=2)
        if np.any(diag <= 0.0):
            k, i = np.argwhere(diag <= 0.0)[0]
            raise UsageError(f"chol must have a positive diagonal; chol[{k}, {i}, {i}] = {diag[k, i]:g}")
        for name, arr in (("F", F), ("e", e), ("chol", chol)):
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)

    # -- shapes -----------------------------------------------------------------------------
    @property
    def K(self) -> int:
        """Horizon (number of control steps)."""
        return self.F.shape[0]

    @property
    def nu(self) -> int:
        """Action dimension."""
        return self.F.shape[1]

    @property
    def nx(self) -> int:
        """State dimension."""
        return self.F.shape[2]

    # -- moments ----------------------------------------------------------------------------
    @property
    def cov(self) -> np.ndarray:
        """Return the covariances ``Σ_k = U_kᵀ U_k``, shape [K, nu, nu]."""
        return np.einsum("kji,kjl->kil", self.chol, self.chol)

    def mean(self, k: int, x: np.ndarray) -> np.ndarray:
        """Return the mean action ``F_k x + e_k``; ``x`` may carry leading batch dimensions."""
        return np.asarray(x, dtype=float) @ self.F[k].T + self.e[k]

    def act(self, k: int, x: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Return a sampled action ``F_k x + e_k + U_kᵀ η``, ``η ~ N(0, I)``."""
        mean = self.mean(k, x)
        eta = rng.standard_normal(mean.shape)
        return mean + eta @ self.chol[k]

    def act_batch(self, k: int, x: np.ndarray, rngs) -> np.ndarray:
        """Return :meth:`act` for each row of ``x [n, nx]``, row ``i``'s noise drawn with ``rngs[i]``."""
        eta = np.stack([rng.standard_normal(self.nu) for rng in rngs])
        return self.mean(k, x) + eta @ self.chol[k]

    def __call__(self, k: int, x: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        return self.act(k, x, rng)

    # -- flat parameters (SPEC §3) -------------------------------------------------------------
    @property
    def layout(self) -> ControllerThetaLayout:
        """Return the per-step layout of ``θ_k``."""
        return theta_step_layout(self.nx, self.nu)

    def to_theta(self) -> np.ndarray:
        """Return the flat parameters ``θ = col(vec F_k, e_k, vech U_k)``, shape [K * size]."""
        lay = self.layout
        rows = [
            np.concatenate(
                [self.F[k].reshape(-1, order="F"), self.e[k], self.chol[k][lay.triu_rows, lay.triu_cols]]
            )
            for k in range(self.K)
        ]
        return np.concatenate(rows)

    @classmethod
    def from_theta(cls, theta: np.ndarray, K: int, nx: int, nu: int) -> "LinearGaussianController":
        """Rebuild a controller from its flat parameters (inverse of :meth:`to_theta`)."""
        lay = theta_step_layout(nx, nu)
        theta = np.asarray(theta, dtype=float)
        if theta.shape != (K * lay.size,):
            raise UsageError(f"theta must have shape ({K * lay.size},) for K={K}, nx={nx}, nu={nu}; got {theta.shape}")
        steps = theta.reshape(K, lay.size)
        F = steps[:, lay.F].reshape(K, nx, nu).transpose(0, 2, 1)
        chol = np.zeros((K, nu, nu))
        chol[:, lay.triu_rows, lay.triu_cols] = steps[:, lay.chol]
        return cls(F=F, e=steps[:, lay.e].copy(), chol=chol)

    @classmethod
    def from_covariance(cls, F, e, cov, computed_by: str | None = None) -> "LinearGaussianController":
        """Build a controller from covariances ``Σ_k`` (must be symmetric positive definite).

        ``computed_by`` names the computation the covariances come from (``"PI²"``): a bad one is
        then a :class:`~emgps_casadi.errors.NumericalError` that says so; without it the
        covariances are the caller's input and a bad one is a :class:`UsageError`.
        """
        cov = finite_array("cov", cov, ndim=3)
        chol = np.empty_like(cov)
        fail = UsageError if computed_by is None else NumericalError
        where = "" if computed_by is None else f"{computed_by}: "
        for k, S in enumerate(cov):
            if not np.allclose(S, S.T, rtol=1e-10, atol=1e-12):
                raise fail(f"{where}cov[{k}] is not symmetric")
            try:
                chol[k] = np.linalg.cholesky(S).T
            except np.linalg.LinAlgError:
                raise fail(f"{where}cov[{k}] is not positive definite") from None
        return cls(F=F, e=e, chol=chol)

    @classmethod
    def constant(cls, K: int, nx: int, nu: int, e=None, variance: float = 1.0, F=None) -> "LinearGaussianController":
        """Return a controller with the same ``F``, ``e`` and ``Σ = variance·I`` at every step."""
        if variance <= 0:
            raise UsageError(f"variance must be positive, got {variance}")
        F = np.zeros((K, nu, nx)) if F is None else np.broadcast_to(np.asarray(F, float), (K, nu, nx)).copy()
        e = np.zeros((K, nu)) if e is None else np.broadcast_to(np.asarray(e, float), (K, nu)).copy()
        chol = np.broadcast_to(np.sqrt(variance) * np.eye(nu), (K, nu, nu)).copy()
        return cls(F=F, e=e, chol=chol)

    def with_params(self, F=None, e=None, chol=None) -> "LinearGaussianController":
        """Return a copy with some of ``F``, ``e``, ``chol`` replaced."""
        return LinearGaussianController(
            F=self.F if F is None else F, e=self.e if e is None else e, chol=self.chol if chol is None else chol
        )


def with_exploration(controller: LinearGaussianController, variance: float) -> LinearGaussianController:
    """Return ``controller`` with every covariance ``Σ_k`` raised to at least ``variance·I``.

    How :attr:`~emgps_casadi.dynamics.DynamicsSettings.exploration_variance` is applied when
    collecting rollouts for the fit: the eigenvalues of ``Σ_k`` below ``variance`` are lifted to
    it; ``F`` and ``e`` are unchanged.
    """
    check_positive("variance", variance)
    return LinearGaussianController.from_covariance(controller.F, controller.e,
                                                    floor_eigenvalues(controller.cov, float(variance)))


def save_controllers(path, controllers: Sequence[LinearGaussianController]) -> None:
    """Write one controller per condition to ``path`` (npz, atomically): ``F{c}``, ``e{c}``, ``chol{c}``."""
    arrays = {}
    for c, ctl in enumerate(controllers):
        arrays[f"F{c}"], arrays[f"e{c}"], arrays[f"chol{c}"] = ctl.F, ctl.e, ctl.chol
    save_npz(path, **arrays)


def load_controllers(path) -> list[LinearGaussianController]:
    """Load the controllers written by :func:`save_controllers`."""
    with np.load(path) as data:
        n = sum(1 for k in data.files if k.startswith("F"))
        return [LinearGaussianController(F=data[f"F{c}"], e=data[f"e{c}"], chol=data[f"chol{c}"]) for c in range(n)]
