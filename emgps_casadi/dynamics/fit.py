"""Fitting the time-varying linear-Gaussian dynamics with a cost channel (SPEC §2).

:func:`fit_dynamics` turns rollouts into the :class:`~emgps_casadi.inference.lgssm.TVLGModel`
of the E-step. Two layers (SPEC §2.5):

1. a **pooled, time-invariant identification** of the state dynamics over all given rollouts
   and time steps (:mod:`.identification`), noise-aware by default: the true states are latent and
   the measurements carry the known covariance ``ϖ I``;
2. **per-step variation around it** by the normal-inverse-Wishart posterior of SPEC §2.2 on
   the tuples ``t_k = [x_k, u_k, x_{k+1}, y_k]``. For the noise-aware methods the tuples are
   built from the *smoothed* true states under the identified model, with the smoother's
   covariances in the second moments (``E[x xᵀ] = m mᵀ + P``, ``E[x_{k+1} x_kᵀ] = m' mᵀ +
   P_{k+1,k}``), so the cost channel ``y_k`` is regressed on denoised ``[x_k; u_k]`` too. The
   NIW prior at step ``k`` is the pooled model written as a joint Gaussian over the tuple:
   its ``[x; u]`` marginal from the GMM prior (or pooled over time without one), its state
   rows from the identification, its cost row from the GMM's conditional (or a pooled
   regression).

The noise-aware methods are ``latent-ipopt``, ``latent-em`` and ``bcls`` (whose identified
model is used for the smoothing in the same way). The naive method is GPS's fit: measured
tuples, the GMM prior as is.

Read top-down, one call of :func:`fit_dynamics` goes: :func:`.identification.identify` (the
pooled model, SPEC §2.5, with its likelihood in :mod:`.likelihood`) → :func:`.latent.smooth_states`
(the denoised tuples) → :class:`.prior.GMMPrior` (SPEC §2.1) → :func:`.posterior.niw_posterior`
and :func:`.posterior.condition_gaussian` (SPEC §2.2) → the model. The helpers below
:func:`fit_dynamics` come in the order it calls them.
"""

from __future__ import annotations

import time
from collections import deque
from typing import NamedTuple, Sequence

import numpy as np

from ..costs import check_cost_channel
from ..inference.lgssm import TVLGModel
from ..numerics import floor_eigenvalues, symmetrise
from ..rollouts import Trajectories
from .identification import identify
from .latent import IdentifiedModel, LatentStates, initial_sample_moments, merge_events, smooth_states
from .posterior import (
    condition_gaussian,
    empirical_moments,
    joint_from_conditional,
    niw_posterior,
)
from .prior import GMMPrior
from .settings import DynamicsSettings
from ..errors import UsageError


class FitReport(NamedTuple):
    """What a call of :func:`fit_dynamics` did; :meth:`to_dict` is its JSON form for a run's history."""

    identified: IdentifiedModel
    """The pooled time-invariant state model (with iteration counts and log-likelihood)."""
    method_requested: str
    """``settings.method``."""
    method_used: str
    """The identification method that produced the model (``identified.method``): differs from
    ``method_requested`` at ``ϖ = 0`` (the naive fit is then the ML fit) or after a fallback."""
    converged: bool
    """Whether the identification met its own convergence criterion (``identified.converged``)."""
    n_iter: int
    """Identification iterations (EM or IPOPT; 0 for the closed forms)."""
    events: tuple
    """Every fallback and shortfall of this fit, one sentence each: from the identification,
    the per-step conditioning and the GMM prior. Empty when everything went to plan."""
    cost_channel: str
    """Which transform of the cost the output row models (``"linear"``: ``-β·Y``; ``"exp"``)."""
    cost_scale: float
    """β of the cost channel."""
    n_rollouts: int
    """Rollouts of the current iteration (the ``M`` of the NIW posterior)."""
    n_pooled: int
    """Rollouts pooled in the identification (current plus history)."""
    prior: str
    """``"gmm"`` or ``"pooled"``: where the NIW prior's ``[x; u]`` marginal and cost row came from."""
    wall_time: float
    """Seconds for the whole fit."""

    def to_dict(self) -> dict:
        """Return the report as plain JSON data (the identified model's arrays left out)."""
        ident = self.identified
        return {
            "method_requested": self.method_requested,
            "method_used": self.method_used,
            "converged": bool(self.converged),
            "iterations": int(self.n_iter),
            "iteration_cap": int(ident.iteration_cap),
            "events": list(self.events),
            "identification_loglik": float(ident.loglik) if np.isfinite(ident.loglik) else None,
            "identification_seconds": float(ident.wall_time),
            # the pooled model's process-noise variances, to set beside the system's truth
            "process_noise": [float(v) for v in np.diag(ident.Q)],
            "cost_channel": self.cost_channel,
            "cost_scale": float(self.cost_scale),
            "n_rollouts": int(self.n_rollouts),
            "n_pooled": int(self.n_pooled),
            "prior": self.prior,
            "seconds": float(self.wall_time),
        }


class DynamicsFitter:
    """Fits the dynamics iteration after iteration, with a buffer, a GMM prior and warm starts.

    Parameters
    ----------
    settings : DynamicsSettings

    Attributes
    ----------
    buffer_ : deque of Trajectories
        The last ``settings.buffer_length`` iterations' rollouts (the current one included).
    prior_ : GMMPrior or None
        The VB-GMM prior (``settings.use_gmm``), refitted each iteration on its own buffer.
    model_ : TVLGModel
        The latest fitted model.
    report_ : dict
        The latest fit's report as JSON data (:meth:`FitReport.to_dict`): method requested and
        used, convergence, iterations and their cap, and every fallback (``"events"``); one per
        iteration for a run's history.
    fit_report_ : FitReport
        The same report with the identified model; ``fit_report_.identified`` warm-starts the
        next identification.

    Examples
    --------
    >>> fitter = DynamicsFitter(DynamicsSettings.for_task(task))   # doctest: +SKIP
    >>> model = fitter.fit(trajectories).model_                     # doctest: +SKIP
    """

    def __init__(self, settings: DynamicsSettings):
        self.settings = settings
        self.buffer_: deque = deque(maxlen=settings.buffer_length)
        self.prior_ = GMMPrior.from_settings(settings) if settings.use_gmm else None
        self.model_: TVLGModel | None = None
        self.fit_report_: FitReport | None = None
        self.report_: dict | None = None

    def fit(self, trajectories: Trajectories) -> "DynamicsFitter":
        """Add an iteration's rollouts and refit; returns ``self``."""
        history = list(self.buffer_)[-(self.settings.buffer_length - 1) :] if self.settings.buffer_length > 1 else []
        init = self.fit_report_.identified if self.fit_report_ is not None else None
        model, report = fit_dynamics(
            trajectories, self.prior_, self.settings, history=history, init=init, return_report=True
        )
        self.buffer_.append(trajectories)
        self.model_, self.fit_report_, self.report_ = model, report, report.to_dict()
        return self


def fit_dynamics(
    trajectories: Trajectories,
    prior: GMMPrior | None = None,
    settings: DynamicsSettings | None = None,
    *,
    history: Sequence[Trajectories] = (),
    init: IdentifiedModel | None = None,
    update_prior: bool = True,
    return_report: bool = False,
):
    """Return the fitted time-varying linear-Gaussian dynamics with a cost channel (SPEC §2).

    Parameters
    ----------
    trajectories : Trajectories
        The current iteration's ``M`` rollouts (of one condition; only ``observations``,
        ``actions`` and ``costs`` are read — never the true ``states``).
    prior : GMMPrior, optional
        A VB-GMM prior over the tuples. Unless ``update_prior=False`` it is refitted in place
        on this fit's tuples first (``prior.fit(tuples)``: its buffer and warm start then work
        across iterations, as in GPS). For the noise-aware methods the tuples are the
        smoothed states. Without a prior, the NIW prior's ``[x; u]`` marginal and cost row are
        pooled over time.
    settings : DynamicsSettings
        Required: it carries the known measurement noise ``ϖ``.
    history : sequence of Trajectories
        Earlier iterations' rollouts (same horizon and dimensions), pooled into the
        identification only; the per-step posterior uses the current rollouts.
    init : IdentifiedModel, optional
        Starting point of the iterative identification (e.g. the previous fit's
        ``report.identified``); default: the naive fit.
    update_prior : bool
    return_report : bool
        Also return a :class:`FitReport`.

    Returns
    -------
    TVLGModel
        ``Ad [K, nx, nx]``, ``Bd [K, nx, nu]``, ``Ay [K, 1, nx]``, ``By [K, 1, nu]``, ``cd [K, nx]``,
        ``cy [K, 1]``, ``Sigma_P [K, nx+1, nx+1]`` (symmetric PD, with the ``Σ^yd`` block), and
        the initial state's mean and covariance (of the smoothed ``x_1`` for the noise-aware
        methods, of ``x̃_1`` for the naive one). And the report if ``return_report``.

    Notes
    -----
    With ``conditioning_mean="empirical"`` (default) the NIW joint is conditioned at the
    empirical mean ``ω̂_k`` of the step's tuples, as GPS does, so the fitted offsets pass
    through the data; ``"posterior"`` conditions at the NIW posterior mean ``ω_k``. The
    covariance is always the NIW posterior ``Λ_k``.

    With ``ϖ = 0`` the states are exact: every method uses the measured tuples and the
    least-squares identification.
    """
    t0 = time.perf_counter()
    if settings is None:
        raise UsageError(
            "fit_dynamics needs settings: DynamicsSettings(measurement_variance=ϖ) (the known noise variance)"
        )
    if not isinstance(trajectories, Trajectories):
        raise TypeError(f"trajectories must be a Trajectories batch, got {type(trajectories).__name__}")
    s = settings
    check_trajectories(trajectories)
    N, K, nx, nu = trajectories.N, trajectories.K, trajectories.nx, trajectories.nu
    history = list(history)
    for i, h in enumerate(history):
        if (h.K, h.nx, h.nu) != (K, nx, nu):
            raise UsageError(f"history[{i}] has (K, nx, nu) = {(h.K, h.nx, h.nu)}, expected {(K, nx, nu)}")
        check_trajectories(h, f"history[{i}]", need_costs=False)
    obs = trajectories.observations
    # the planned actions (GPS) or the ones the system applied, clipped to its bounds (SPEC §2.5 fill)
    actions_of = (lambda t: t.applied) if s.fit_actions == "applied" else (lambda t: t.actions)
    act = actions_of(trajectories)
    pooled_obs = np.concatenate([h.observations for h in history] + [obs])
    pooled_act = np.concatenate([actions_of(h) for h in history] + [act])

    ident = identify(pooled_obs, pooled_act, s, init)
    events = list(ident.events)
    y = cost_channel_values(trajectories.costs, s.cost_channel, s.cost_scale)
    noise_aware = s.method != "naive" and not s.noise_free
    nz = nx + nu
    R = None if s.noise_free else s.measurement_covariance(nx)

    def latent_tuples(A, B, c, Q, m1, P1):
        st = smooth_states(A, B, c, Q, m1, P1, R, obs, act)
        return st, dynamics_tuples(st.means, act, y), _latent_tuple_cov(st, nx, nu)

    if noise_aware:
        states, tuples, extra = latent_tuples(ident.A, ident.B, ident.c, ident.Q, ident.x1_mean, ident.x1_cov)
    else:
        states, tuples, extra = None, dynamics_tuples(obs, act, y), None

    gmm_moments = None
    if prior is not None:
        if update_prior or not prior.is_fitted:
            prior.fit(tuples)
            if not prior.converged_:
                events.append(f"GMM prior: stopped at max_iter = {prior.max_iter} VB iterations before "
                              f"tol = {prior.tol:g}; used the unconverged mixture")
        gmm_moments = prior.per_step(tuples)
        events.extend(f"GMM prior: {e}" for e in prior.events_)

    if noise_aware:
        prior_mean, prior_cov = _niw_prior(tuples, extra, ident, gmm_moments, s, nx, nu, events)
    else:
        prior_mean, prior_cov = _naive_prior(tuples, gmm_moments, s, nz)
    A, c, Sigma = _posterior_model(tuples, extra, prior_mean, prior_cov, s, nx, nu, events)

    if noise_aware:
        # MAP-EM refinement of the per-step model with the prior held fixed (SPEC §2.5: a
        # time-varying fit needs the prior on the noise, which the NIW provides).
        m1, P1 = ident.x1_mean, ident.x1_cov
        for _ in range(s.tv_iterations):
            Q = floor_eigenvalues(Sigma[:, :nx, :nx], s.min_variance)
            states, tuples, extra = latent_tuples(A[:, :nx, :nx], A[:, :nx, nx:], c[:, :nx], Q, m1, P1)
            A, c, Sigma = _posterior_model(tuples, extra, prior_mean, prior_cov, s, nx, nu, events)
    if states is None:
        x1_mean, x1_cov = initial_sample_moments(obs[:, 0], 0.0, s.min_variance)
    else:
        x1_mean, x1_cov = initial_sample_moments(states.means[:, 0], states.covs[0], s.min_variance)
    # A model of the true states (noise-aware methods) is driven by a controller that sees
    # x̃ = x + ε; the naive model's state *is* x̃, so its controller sees it exactly.
    measurement_variance = np.diag(s.measurement_covariance(nx)) if s.method != "naive" else np.zeros(nx)
    model = _to_model(A, c, Sigma, x1_mean, x1_cov, nx, measurement_variance)
    if not return_report:
        return model
    report = FitReport(
        identified=ident, method_requested=s.method, method_used=ident.method, converged=ident.converged,
        n_iter=ident.n_iter, events=merge_events(events), cost_channel=s.cost_channel, cost_scale=s.cost_scale,
        n_rollouts=N, n_pooled=pooled_obs.shape[0], prior="gmm" if prior is not None else "pooled",
        wall_time=time.perf_counter() - t0,
    )
    return model, report


# -- the steps of the fit, in the order fit_dynamics takes them ------------------------------


def check_trajectories(traj: Trajectories, name: str = "trajectories", need_costs: bool = True) -> None:
    """Raise ``ValueError`` naming the rollout and time step of the first NaN or infinite value."""
    arrays = {"observations": traj.observations, "actions": traj.actions}
    if need_costs:
        arrays["costs"] = traj.costs
    for field, arr in arrays.items():
        arr = np.asarray(arr, dtype=float)
        bad = ~np.isfinite(arr)
        if np.any(bad):
            idx = tuple(np.argwhere(bad)[0])
            raise UsageError(
                f"{name}.{field} contains a non-finite value ({arr[idx]}) at rollout (sample) {idx[0]}, "
                f"time step {idx[1]}"
            )


def cost_channel_values(costs, channel: str = "linear", scale: float = 0.01) -> np.ndarray:
    """Return the cost channel ``y_k`` modelled by the dynamics fit (SPEC §1, §6).

    Parameters
    ----------
    costs : array [..., K]
        The quadratic costs ``Y_k`` (``Trajectories.costs``).
    channel : {"linear", "exp"}
        ``"linear"``: ``y = -β·Y`` (the log of the paper's observation, computed from ``Y`` so it
        never underflows); ``"exp"``: ``y = exp(-β·Y)`` (paper eq. 4).
    scale : float
        β.

    Returns
    -------
    array [..., K]
    """
    costs = np.asarray(costs, dtype=float)
    if check_cost_channel(channel) == "linear":
        return -scale * costs
    return np.exp(-scale * costs)


def dynamics_tuples(states, actions, y) -> np.ndarray:
    """Return the tuples ``t_k = [x_k, u_k, x_{k+1}, y_k]`` of SPEC §2.

    Parameters
    ----------
    states : array [N, K+1, nx]
        Measured (or smoothed) states.
    actions : array [N, K, nu]
    y : array [N, K]
        Cost channel.

    Returns
    -------
    array [N, K, 2·nx + nu + 1]
    """
    return np.concatenate([states[:, :-1], actions, states[:, 1:], np.asarray(y)[..., None]], axis=2)


def _latent_tuple_cov(states: LatentStates, nx: int, nu: int) -> np.ndarray:
    """Return ``Cov(t_k | data)`` [K, D, D]: only the latent ``x_k, x_{k+1}`` blocks are non-zero."""
    K = states.cross_covs.shape[0]
    D = 2 * nx + nu + 1
    out = np.zeros((K, D, D))
    a, b = slice(0, nx), slice(nx + nu, 2 * nx + nu)
    out[:, a, a] = states.covs[:K]
    out[:, b, b] = states.covs[1:]
    out[:, b, a] = states.cross_covs
    out[:, a, b] = np.swapaxes(states.cross_covs, 1, 2)
    return out


def _niw_prior(tuples, extra_cov, ident: IdentifiedModel, gmm_moments, s: DynamicsSettings, nx: int, nu: int,
               events: list):
    """Return the per-step NIW prior ``(ω0 [K, D], Λ0 [K, D, D])`` around the pooled model."""
    K, D = tuples.shape[1], tuples.shape[2]
    nz = nx + nu
    if gmm_moments is not None:
        mean_z, cov_zz = gmm_moments.mean[:, :nz], gmm_moments.cov[:, :nz, :nz]
        # The GMM's own conditional supplies the cost row: it follows the cost's curvature
        # along the trajectory, which one pooled linear regression cannot.
        Ag, cg, Sg = _condition(gmm_moments.mean, gmm_moments.cov, nz, s, events, "GMM prior")
        Ay, cy, Syy, Sxy = Ag[:, nx:], cg[:, nx:], Sg[:, nx:, nx:], Sg[:, :nx, nx:]
    else:
        pm, pc = _pooled_moments(tuples, extra_cov)
        mean_z, cov_zz = np.broadcast_to(pm[:nz], (K, nz)), np.broadcast_to(pc[:nz, :nz], (K, nz, nz))
        Ap, cp, Sp = _condition(pm, pc, nz, s, events, "pooled prior")
        Ay, cy, Syy, Sxy = (np.broadcast_to(a, (K,) + a.shape) for a in (Ap[nx:], cp[nx:], Sp[nx:, nx:], Sp[:nx, nx:]))
    Ax = np.broadcast_to(np.concatenate([ident.A, ident.B], axis=1), (K, nx, nz))
    A0 = np.concatenate([Ax, Ay], axis=1)
    c0 = np.concatenate([np.broadcast_to(ident.c, (K, nx)), cy], axis=1)
    Sig = np.empty((K, D - nz, D - nz))
    Sig[:, :nx, :nx] = ident.Q
    Sig[:, :nx, nx:] = Sxy
    Sig[:, nx:, :nx] = np.swapaxes(Sxy, 1, 2)
    Sig[:, nx:, nx:] = Syy
    Sig = floor_eigenvalues(Sig, s.min_variance)
    cov_zz = symmetrise(cov_zz) + s.regularization * np.eye(nz)
    return joint_from_conditional(mean_z, cov_zz, A0, c0, Sig)


def _naive_prior(tuples, gmm_moments, s: DynamicsSettings, nz: int):
    """Return GPS's prior: the GMM's per-step moments, or the tuples pooled over time."""
    K, D = tuples.shape[1], tuples.shape[2]
    if gmm_moments is not None:
        return gmm_moments.mean, gmm_moments.cov
    pm, pc = _pooled_moments(tuples, None)
    pc = pc.copy()
    pc[:nz, :nz] += s.regularization * np.eye(nz)
    return np.broadcast_to(pm, (K, D)), np.broadcast_to(pc, (K, D, D))


def _pooled_moments(tuples, extra_cov):
    """Return the mean and covariance of the tuples pooled over rollouts and time steps."""
    M, K, D = tuples.shape
    flat = tuples.reshape(M * K, D)
    mean = flat.mean(axis=0)
    d = flat - mean
    cov = d.T @ d / (M * K) + (0.0 if extra_cov is None else extra_cov.mean(axis=0))
    return mean, symmetrise(cov)


def _condition(mean, cov, nz: int, s: DynamicsSettings, events: list, stage: str):
    """Return :func:`condition_gaussian`'s output; its fallbacks go into ``events`` under ``stage``."""
    found: list[str] = []
    out = condition_gaussian(mean, cov, nz, s.regularization, found)
    events.extend(f"{stage} {e}" for e in found)
    return out


def _posterior_model(tuples, extra_cov, prior_mean, prior_cov, s: DynamicsSettings, nx: int, nu: int, events: list):
    """Return ``(A [K, nx+1, nz], c [K, nx+1], Σ^P [K, nx+1, nx+1])`` of SPEC §2.2–2.3."""
    M = tuples.shape[0]
    nz = nx + nu
    mean_hat, cov_hat = empirical_moments(tuples, extra_cov)
    k0 = n0 = s.prior_strength
    mean, cov = niw_posterior(mean_hat, cov_hat, M, prior_mean, prior_cov, k0, n0)
    at = mean_hat if s.conditioning_mean == "empirical" else mean
    A, c, Sigma = _condition(at, cov, nz, s, events, "per-step posterior")
    return A, c, floor_eigenvalues(Sigma, s.min_variance)


def _to_model(A, c, Sigma, x1_mean, x1_cov, nx: int, measurement_variance) -> TVLGModel:
    return TVLGModel(
        Ad=A[:, :nx, :nx], Bd=A[:, :nx, nx:], Ay=A[:, nx:, :nx], By=A[:, nx:, nx:], cd=c[:, :nx], cy=c[:, nx:],
        Sigma_P=Sigma, x1_mean=x1_mean, x1_cov=x1_cov, measurement_variance=measurement_variance,
    )
