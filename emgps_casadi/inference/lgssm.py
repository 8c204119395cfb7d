"""Time-varying linear-Gaussian state-space models and the closed loop (SPEC §3).

Two containers, both frozen dataclasses of time-major arrays, validated on construction:

- :class:`TVLGModel`, the fitted dynamics ``[x_{k+1}; y_k] = [[Ad, Bd], [Ay, By]] [x_k; u_k]
  + [cd; cy] + noise``, ``noise ~ N(0, Σ^P_k)`` (what the dynamics fit of SPEC §2 produces);
- :class:`LGSSM`, a state-space model ``x_{k+1} = A x + B u + b + w``, ``y = C x + D u + d + v``
  with correlated noise ``Cov([w; v]) = [[Q, S], [Sᵀ, R]]``, which the Kalman filter and
  smoother of SPEC §4 run on.

:func:`closed_loop` substitutes a linear-Gaussian controller into a :class:`TVLGModel` and
returns the :class:`LGSSM` of SPEC §3, with ``u`` marginalised out.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from ..numerics import symmetrise
from ..errors import UsageError, finite_array

_SYM_RTOL = 1e-9
"""Relative asymmetry tolerated in covariances (rounding from products such as ``B Σ Bᵀ``)."""

_PSD_RTOL = 1e-10
"""Smallest eigenvalue tolerated below zero, relative to the largest, in a PSD covariance."""


def _as_array(owner: str, name: str, value, shape: tuple) -> np.ndarray:
    return finite_array(f"{owner}.{name}", value, shape=shape)


def _check_psd(owner: str, name: str, mats: np.ndarray, strict: bool = False) -> np.ndarray:
    """Return the symmetrised ``mats[k]``; raise if one is asymmetric, indefinite or (strict) singular."""
    if mats.shape[0] == 0:
        return mats.copy()
    scale = np.maximum(1.0, np.max(np.abs(mats), axis=(1, 2)))
    asym = np.max(np.abs(mats - np.swapaxes(mats, 1, 2)), axis=(1, 2))
    bad = np.flatnonzero(asym > _SYM_RTOL * scale)
    if bad.size:
        k = int(bad[0])
        raise UsageError(f"{owner}.{name}[{k}] is not symmetric (max |M - Mᵀ| = {asym[k]:.3g})")
    out = symmetrise(mats)
    eig = np.linalg.eigvalsh(out)  # all steps in one call, ascending per step
    top = np.maximum(1.0, np.max(np.abs(eig), axis=1))
    bad = np.flatnonzero(eig[:, 0] < -_PSD_RTOL * top)
    if bad.size:
        k = int(bad[0])
        raise UsageError(f"{owner}.{name}[{k}] is not positive semi-definite (smallest eigenvalue {eig[k, 0]:.3g})")
    bad = np.flatnonzero(eig[:, 0] <= _PSD_RTOL * top) if strict else bad
    if bad.size:
        k = int(bad[0])
        raise UsageError(f"{owner}.{name}[{k}] is not positive definite (smallest eigenvalue {eig[k, 0]:.3g})")
    return out


def _freeze(obj, **arrays) -> None:
    for name, arr in arrays.items():
        if arr is not None:
            arr.setflags(write=False)
        object.__setattr__(obj, name, arr)


@dataclass(frozen=True)
class LGSSM:
    """A time-varying linear-Gaussian state-space model with correlated noise (SPEC §3–§4).

    ``x_{k+1} = A_k x_k + B_k u_k + b_k + w_k``, ``y_k = C_k x_k + D_k u_k + d_k + v_k``,
    ``Cov([w_k; v_k]) = [[Q_k, S_k], [S_kᵀ, R_k]]``, for k = 1..K (array index 0..K-1); the
    states are ``x_1 .. x_{K+1}``. ``u_k`` is a *known* input sequence (used by the latent-state
    identification of SPEC §2.5); leave ``B`` and ``D`` as ``None`` for a model without inputs.

    Parameters
    ----------
    A : array [K, nx, nx]
        State transitions.
    b : array [K, nx]
        State offsets.
    C : array [K, ny, nx]
        Measurement matrices.
    d : array [K, ny]
        Measurement offsets.
    Q : array [K, nx, nx]
        Process-noise covariances.
    R : array [K, ny, ny]
        Measurement-noise covariances (positive definite).
    S : array [K, nx, ny]
        Cross-covariances ``Cov(w_k, v_k)``; the joint ``[[Q, S], [Sᵀ, R]]`` must be PSD.
    B : array [K, nx, nu], optional
        Input matrices of the state equation.
    D : array [K, ny, nu], optional
        Input matrices of the measurement equation.

    Notes
    -----
    The covariances are stored symmetrised. If only one of ``B``, ``D`` is given the other is
    filled with zeros.
    """

    A: np.ndarray
    b: np.ndarray
    C: np.ndarray
    d: np.ndarray
    Q: np.ndarray
    R: np.ndarray
    S: np.ndarray
    B: np.ndarray | None = None
    D: np.ndarray | None = None

    def __post_init__(self):
        A = np.asarray(self.A, dtype=float)
        C = np.asarray(self.C, dtype=float)
        if A.ndim != 3 or A.shape[1] != A.shape[2]:
            raise UsageError(f"LGSSM.A must have shape (K, nx, nx), got {A.shape}")
        if C.ndim != 3:
            raise UsageError(f"LGSSM.C must have shape (K, ny, nx), got {C.shape}")
        K, nx, _ = A.shape
        ny = C.shape[1]
        arrays = {
            "A": _as_array("LGSSM", "A", A, (K, nx, nx)),
            "b": _as_array("LGSSM", "b", self.b, (K, nx)),
            "C": _as_array("LGSSM", "C", C, (K, ny, nx)),
            "d": _as_array("LGSSM", "d", self.d, (K, ny)),
            "Q": _as_array("LGSSM", "Q", self.Q, (K, nx, nx)),
            "R": _as_array("LGSSM", "R", self.R, (K, ny, ny)),
            "S": _as_array("LGSSM", "S", self.S, (K, nx, ny)),
        }
        B, D = self.B, self.D
        if B is not None or D is not None:
            ref = np.asarray(B if B is not None else D, dtype=float)
            if ref.ndim != 3:
                raise UsageError(f"LGSSM.{'B' if B is not None else 'D'} must have 3 dimensions, got shape {ref.shape}")
            nu = ref.shape[2]
            B = np.zeros((K, nx, nu)) if B is None else B
            D = np.zeros((K, ny, nu)) if D is None else D
            arrays["B"] = _as_array("LGSSM", "B", B, (K, nx, nu))
            arrays["D"] = _as_array("LGSSM", "D", D, (K, ny, nu))
        else:
            arrays["B"] = arrays["D"] = None
        # SPEC §3: the *joint* noise covariance must be PSD (Q alone is not enough with S ≠ 0).
        joint = np.block([[arrays["Q"], arrays["S"]], [np.swapaxes(arrays["S"], 1, 2), arrays["R"]]])
        joint = _check_psd("LGSSM", "[[Q, S], [Sᵀ, R]]", joint)
        arrays["Q"] = np.ascontiguousarray(joint[:, :nx, :nx])
        arrays["R"] = _check_psd("LGSSM", "R", np.ascontiguousarray(joint[:, nx:, nx:]), strict=True)
        _freeze(self, **arrays)

    @property
    def K(self) -> int:
        """Number of steps (measurements ``y_1 .. y_K``)."""
        return self.A.shape[0]

    @property
    def nx(self) -> int:
        """State dimension."""
        return self.A.shape[1]

    @property
    def ny(self) -> int:
        """Measurement dimension."""
        return self.C.shape[1]

    @property
    def nu(self) -> int:
        """Known-input dimension (0 without inputs)."""
        return 0 if self.B is None else self.B.shape[2]

    @property
    def has_inputs(self) -> bool:
        """Whether the model has known inputs (``B``, ``D``)."""
        return self.B is not None


@dataclass(frozen=True)
class TVLGModel:
    """Fitted time-varying linear-Gaussian dynamics with a cost channel (SPEC §2.3).

    ``[x_{k+1}; y_k] = [[Ad_k, Bd_k], [Ay_k, By_k]] [x_k; u_k] + [cd_k; cy_k] + n_k``,
    ``n_k ~ N(0, Sigma_P_k)``, ``x_1 ~ N(x1_mean, x1_cov)``.

    Parameters
    ----------
    Ad : array [K, nx, nx]
    Bd : array [K, nx, nu]
    Ay : array [K, ny, nx]
    By : array [K, ny, nu]
    cd : array [K, nx]
    cy : array [K, ny]
    Sigma_P : array [K, nx+ny, nx+ny]
        Joint noise covariance ``[[Σ^d, Σ^dy], [Σ^yd, Σ^y]]`` (symmetric PSD).
    x1_mean : array [nx]
    x1_cov : array [nx, nx]
        Initial-state covariance (symmetric PSD; may be singular, e.g. ``diag(0.1, 0.1, 0, 0)``).
    measurement_variance : float or array [nx], optional
        Variances ϖ of the noise on the states a controller acts on (``u = F x̃ + e``,
        ``x̃ = x + N(0, diag ϖ)``, SPEC §1). The closed loop then carries the action noise
        ``Σ_k + F_k diag(ϖ) F_kᵀ`` (:func:`closed_loop_noise`). Default 0: exact state feedback.
    """

    Ad: np.ndarray
    Bd: np.ndarray
    Ay: np.ndarray
    By: np.ndarray
    cd: np.ndarray
    cy: np.ndarray
    Sigma_P: np.ndarray
    x1_mean: np.ndarray
    x1_cov: np.ndarray
    measurement_variance: np.ndarray | float = 0.0

    def __post_init__(self):
        Ad = np.asarray(self.Ad, dtype=float)
        Bd = np.asarray(self.Bd, dtype=float)
        Ay = np.asarray(self.Ay, dtype=float)
        if Ad.ndim != 3 or Ad.shape[1] != Ad.shape[2]:
            raise UsageError(f"TVLGModel.Ad must have shape (K, nx, nx), got {Ad.shape}")
        if Bd.ndim != 3:
            raise UsageError(f"TVLGModel.Bd must have shape (K, nx, nu), got {Bd.shape}")
        if Ay.ndim != 3:
            raise UsageError(f"TVLGModel.Ay must have shape (K, ny, nx), got {Ay.shape}")
        K, nx, _ = Ad.shape
        nu, ny = Bd.shape[2], Ay.shape[1]
        arrays = {
            "Ad": _as_array("TVLGModel", "Ad", Ad, (K, nx, nx)),
            "Bd": _as_array("TVLGModel", "Bd", Bd, (K, nx, nu)),
            "Ay": _as_array("TVLGModel", "Ay", Ay, (K, ny, nx)),
            "By": _as_array("TVLGModel", "By", self.By, (K, ny, nu)),
            "cd": _as_array("TVLGModel", "cd", self.cd, (K, nx)),
            "cy": _as_array("TVLGModel", "cy", self.cy, (K, ny)),
            "Sigma_P": _as_array("TVLGModel", "Sigma_P", self.Sigma_P, (K, nx + ny, nx + ny)),
            "x1_mean": _as_array("TVLGModel", "x1_mean", self.x1_mean, (nx,)),
            "x1_cov": _as_array("TVLGModel", "x1_cov", self.x1_cov, (nx, nx)),
        }
        arrays["Sigma_P"] = _check_psd("TVLGModel", "Sigma_P", arrays["Sigma_P"])
        arrays["x1_cov"] = _check_psd("TVLGModel", "x1_cov", arrays["x1_cov"][None])[0]
        w = finite_array("TVLGModel.measurement_variance", self.measurement_variance)
        if w.ndim > 1 or w.size not in (1, nx) or np.any(w < 0):
            raise UsageError(
                f"TVLGModel.measurement_variance must be a non-negative variance or one per state ({nx}), got {self.measurement_variance!r}"
            )
        arrays["measurement_variance"] = np.broadcast_to(w.reshape(-1), (nx,)).copy()
        _freeze(self, **arrays)

    def replace(self, **changes) -> "TVLGModel":
        """Return a validated copy with some fields replaced."""
        return dataclasses.replace(self, **changes)

    @property
    def K(self) -> int:
        """Horizon."""
        return self.Ad.shape[0]

    @property
    def nx(self) -> int:
        """State dimension."""
        return self.Ad.shape[1]

    @property
    def nu(self) -> int:
        """Action dimension."""
        return self.Bd.shape[2]

    @property
    def ny(self) -> int:
        """Cost-channel (measurement) dimension."""
        return self.Ay.shape[1]

    @property
    def BP(self) -> np.ndarray:
        """Return the stacked input matrices ``B^P_k = [Bd_k; By_k]``, shape [K, nx+ny, nu]."""
        return np.concatenate([self.Bd, self.By], axis=1)

    @property
    def Abar(self) -> np.ndarray:
        """Return ``Ā_k = [[Ad_k, cd_k], [Ay_k, cy_k]]``, shape [K, nx+ny, nx+1] (SPEC §5)."""
        top = np.concatenate([self.Ad, self.cd[:, :, None]], axis=2)
        bottom = np.concatenate([self.Ay, self.cy[:, :, None]], axis=2)
        return np.concatenate([top, bottom], axis=1)

    def as_lgssm(self) -> LGSSM:
        """Return the open-loop model with ``u`` as a known input (``B = Bd``, ``D = By``)."""
        nx = self.nx
        P = self.Sigma_P
        return LGSSM(
            A=self.Ad, b=self.cd, C=self.Ay, d=self.cy,
            Q=P[:, :nx, :nx], R=P[:, nx:, nx:], S=P[:, :nx, nx:], B=self.Bd, D=self.By,
        )


def _check_controller(model: TVLGModel, controller) -> None:
    shape = (controller.K, controller.nu, controller.nx)
    if shape != (model.K, model.nu, model.nx):
        raise UsageError(
            f"controller (K, nu, nx) = {shape} does not match the model's {(model.K, model.nu, model.nx)}"
        )


def effective_action_cov(model: TVLGModel, controller) -> np.ndarray:
    """Return the action noise ``Σ_k + F_k diag(ϖ) F_kᵀ`` of a controller acting on measured states, [K, nu, nu].

    ``u = F(x + ε) + e + Uᵀη`` with fresh ``ε ~ N(0, diag ϖ)`` each step is ``F x + e`` plus
    independent noise of that covariance; with ``ϖ = 0`` it is ``Σ_k``.
    """
    F = controller.F
    return controller.cov + np.einsum("kui,i,kvi->kuv", F, model.measurement_variance, F)


def closed_loop_noise(model: TVLGModel, controller) -> np.ndarray:
    """Return the closed-loop joint noise covariance ``Π_k = Σ^P_k + B^P Σ^eff_k B^Pᵀ`` (SPEC §3).

    ``Σ^eff_k`` is :func:`effective_action_cov` (``Σ_k`` when the model's measurement noise is 0).

    Returns
    -------
    array [K, nx+ny, nx+ny]
    """
    _check_controller(model, controller)
    BP = model.BP
    Pi = model.Sigma_P + np.einsum("kiu,kuv,kjv->kij", BP, effective_action_cov(model, controller), BP)
    return symmetrise(Pi)


def closed_loop_gamma(model: TVLGModel, controller) -> np.ndarray:
    """Return ``Γ_k = Ā_k + B^P_k [F_k, e_k] = [[Ã, b̃], [C̃, d̃]]``, shape [K, nx+ny, nx+1] (SPEC §5)."""
    _check_controller(model, controller)
    G = np.concatenate([controller.F, controller.e[:, :, None]], axis=2)
    return model.Abar + model.BP @ G


def closed_loop(model: TVLGModel, controller) -> LGSSM:
    """Return the closed-loop state-space model of ``model`` under ``controller`` (SPEC §3).

    ``Ã = Ad + Bd F``, ``b̃ = Bd e + cd``, ``C̃ = Ay + By F``, ``d̃ = By e + cy`` and
    ``[[Q̃, S̃], [S̃ᵀ, R̃]] = Π = Σ^P + B^P Σ B^Pᵀ``; the correlation ``S̃ = Σ^dy + Bd Σ Byᵀ`` is kept.

    Parameters
    ----------
    model : TVLGModel
    controller : LinearGaussianController
        With ``F[K, nu, nx]``, ``e[K, nu]`` and ``Σ_k = cholᵀ chol``.

    Returns
    -------
    LGSSM
        Without known inputs; the initial state is ``N(model.x1_mean, model.x1_cov)``.
    """
    Gamma = closed_loop_gamma(model, controller)
    Pi = closed_loop_noise(model, controller)
    nx = model.nx
    return LGSSM(
        A=Gamma[:, :nx, :nx], b=Gamma[:, :nx, nx], C=Gamma[:, nx:, :nx], d=Gamma[:, nx:, nx],
        Q=Pi[:, :nx, :nx], R=Pi[:, nx:, nx:], S=Pi[:, :nx, nx:],
    )
