"""Pooled, time-invariant identification of the state dynamics from noisy measurements (SPEC §2.5).

The measured states ``x̃_k = x_k + N(0, R)``, ``R = ϖ I`` known, feed a model
``x_{k+1} = A x_k + B u_k + c + w``, ``w ~ N(0, Q)``, ``x_1 ~ N(m1, P1)`` (:mod:`.latent`),
pooled over the time steps and rollouts given. Methods:

- ``"naive"``: least squares of ``x̃_{k+1}`` on ``[x̃_k, u_k, 1]``, an errors-in-variables fit
  that stays biased however much data it gets;
- ``"bcls"``: the same normal equations with the known noise moments subtracted, including
  the ``u``–noise correlation that feedback on ``x̃`` creates;
- ``"latent-em"``: Shumway–Stoffer EM with the true states latent: the E-step is the Kalman
  smoother of :mod:`emgps_casadi.inference` over all rollouts at once, the M-step closed form;
- ``"latent-ipopt"``: the same Kalman likelihood maximised by IPOPT with exact derivatives
  (the graph of :mod:`.likelihood`).

Nothing is relabelled: every result says in ``method`` what produced it and lists in
``events`` each fallback taken (a pseudo-inverse, a solver that stopped short, a return to
the starting point), so the fit report shows what happened.
"""

from __future__ import annotations

import logging
import time
import warnings
from functools import lru_cache

import casadi as ca
import numpy as np
from scipy import linalg as sla

from .identification_hessian import IdentificationHessLag
from .latent import IdentifiedModel, LatentStates, initial_sample_moments, merge_events, model_loglik, smooth_states
from .likelihood import (
    identification_layout,
    identification_loglik_function,
    pack_identification_data,
    pack_theta,
    process_noise_log_prior,
    process_noise_log_prior_function,
    process_noise_prior_coefficients,
    theta_lower_bounds,
    unpack_theta,
)
from ..errors import UsageError
from ..numerics import floor_eigenvalues

log = logging.getLogger(__name__)


def _event(events: list | None, message: str, level: int = logging.INFO) -> None:
    """Record ``message`` in ``events`` (and the log): a fallback is reported, never only logged."""
    log.log(level, "%s", message)
    if events is not None:
        events.append(message)


# -- closed forms ------------------------------------------------------------------------------


def _regressors(x, u):
    """Return ``[x, u, 1]`` rows for all transitions, shape [N*K, nx+nu+1]."""
    N, K, _ = u.shape
    return np.concatenate([x.reshape(N * K, -1), u.reshape(N * K, -1), np.ones((N * K, 1))], axis=1)


ILL_CONDITIONED = 1e10
"""Condition number of the normal equations above which a fit records that the solve may be
inaccurate (its error bound ``cond·eps`` exceeds about ``2e-6``)."""


def _solve_right(M, Sxz, n_terms: int, events: list | None, what: str):
    """Return ``Θ = Sxz M⁻¹``; a singular ``M`` falls back to the pseudo-inverse, recorded in ``events``.

    Singular means numerical rank below ``n``: a singular value at most ``max(n, n_terms)·eps·σ_max``
    (``numpy.linalg.matrix_rank``'s tolerance for the ``[n_terms, n]`` regressors whose products
    ``M`` averages). The rounding of such a sum grows with ``n_terms`` in any summation order, so
    exactly dependent regressors are singular on every BLAS kernel. A full-rank ``M`` with
    ``σ_max/σ_min > ILL_CONDITIONED`` is solved as it is and recorded as ill-conditioned.
    """
    U, s, Vt = np.linalg.svd(M)
    tol = max(M.shape[0], n_terms) * np.finfo(float).eps * s[0]
    if not s[-1] > tol:
        _event(events, f"{what}: the normal equations are singular; used the pseudo-inverse (minimum-norm fit)")
        keep = s > tol
        return (Sxz @ Vt[keep].T / s[keep]) @ U[:, keep].T
    if s[0] > ILL_CONDITIONED * s[-1]:
        _event(events, f"{what}: the normal equations are ill-conditioned; the solve may be inaccurate")
    with warnings.catch_warnings():
        # The rank decision above replaces LAPACK's condition estimate.
        warnings.simplefilter("ignore", sla.LinAlgWarning)
        return sla.solve(M.T, Sxz.T, check_finite=False).T


def _solve_normal(Szz, Sxz, nxu: int, regularization: float, n_terms: int, events: list | None, what: str):
    """Return ``Θ = Sxz Szz⁻¹`` with ``regularization`` on the ``[x, u]`` block (constant inputs)."""
    M = Szz.copy()
    M[:nxu, :nxu] += regularization * np.eye(nxu)
    return _solve_right(M, Sxz, n_terms, events, what)


def _closed_form_result(A, B, c, Q, m1, P1, method, R, observations, actions, t0, with_loglik, events):
    model = IdentifiedModel(
        A=A, B=B, c=c, Q=Q, x1_mean=m1, x1_cov=P1, method=method, n_iter=0, loglik=np.nan,
        history=np.zeros(0), converged=True, wall_time=0.0, events=tuple(events),
    )
    ll = model_loglik(model, R, observations, actions) if with_loglik else np.nan
    return model._replace(loglik=ll, history=np.array([ll]), wall_time=time.perf_counter() - t0)


def naive_fit(observations, actions, R, min_variance=1e-6, regularization=1e-6, with_loglik=True) -> IdentifiedModel:
    """Return the least-squares fit on the measured states, ignoring their noise (SPEC §2.5).

    ``[A B c] = argmin Σ ‖x̃_{k+1} - A x̃_k - B u_k - c‖²``, ``Q`` the residual covariance,
    ``x1`` the moments of ``x̃_1``. Biased towards ``A = 0`` when ``Var(x) ≪ ϖ``.

    Parameters
    ----------
    observations : array [N, K+1, nx]
    actions : array [N, K, nu]
    R : array [nx, nx]
        Measurement covariance (used only for the reported log-likelihood; pass a PD matrix).
    min_variance, regularization : float
    with_loglik : bool
        Whether to compute the Kalman log-likelihood of the result (one smoother pass).

    Returns
    -------
    IdentifiedModel
    """
    t0 = time.perf_counter()
    N, K, nu = actions.shape
    nx = observations.shape[2]
    Z = _regressors(observations[:, :-1], actions)
    X1 = observations[:, 1:].reshape(N * K, nx)
    T = N * K
    events: list[str] = []
    Theta = _solve_normal(Z.T @ Z / T, X1.T @ Z / T, nx + nu, regularization, T, events, "naive")
    res = X1 - Z @ Theta.T
    Q = floor_eigenvalues(res.T @ res / T, min_variance)
    m1, P1 = initial_sample_moments(observations[:, 0], 0.0, min_variance)
    A, B, c = Theta[:, :nx], Theta[:, nx : nx + nu], Theta[:, -1]
    return _closed_form_result(A, B, c, Q, m1, P1, "naive", R, observations, actions, t0, with_loglik, events)


def feedback_gains(observations, actions, regularization=1e-6) -> np.ndarray:
    """Return the per-step regression of ``u_k`` on ``[x̃_k, 1]``: the controller's gains ``F_k``.

    A controller fed the measured state is ``u = F x̃ + e + noise``, so this regression is
    unbiased for ``F`` (its regressor *is* ``x̃``). With fewer rollouts than ``nx + 2`` the
    gains are pooled over time (one ``F``, per-step offsets).

    Returns
    -------
    array [K, nu, nx]
    """
    N, K, nu = actions.shape
    nx = observations.shape[2]
    x = observations[:, :-1]
    if N >= nx + 2:
        xc = x - x.mean(axis=0)
        uc = actions - actions.mean(axis=0)
        Sxx = np.einsum("nki,nkj->kij", xc, xc) + regularization * np.eye(nx)
        Sux = np.einsum("nki,nkj->kij", uc, xc)
        return np.swapaxes(np.linalg.solve(Sxx, np.swapaxes(Sux, 1, 2)), 1, 2)
    xc = (x - x.mean(axis=0)).reshape(-1, nx)
    uc = (actions - actions.mean(axis=0)).reshape(-1, nu)
    F = np.linalg.solve(xc.T @ xc + regularization * np.eye(nx), xc.T @ uc).T
    return np.broadcast_to(F, (K, nu, nx)).copy()


def bcls_fit(observations, actions, R, min_variance=1e-6, regularization=1e-6, with_loglik=True) -> IdentifiedModel:
    """Return the bias-compensated least-squares fit (SPEC §2.5, sysid-prototype-findings).

    The true-state normal equations ``E[x' zᵀ] = Θ E[z zᵀ]``, ``z = [x; u; 1]``, rewritten in
    measured moments: ``E[x̃ x̃ᵀ] - R`` for the state block, and ``E[x̃ uᵀ] - R F_kᵀ`` for the
    state–input block, because feedback on ``x̃`` correlates ``u_k`` with the noise ``ε_k``. The
    ``ε_k`` carried into ``x̃_{k+1}`` through ``B u_k`` cancels on the other side, so the
    corrected system ``S_x'z = Θ M`` is not symmetric. ``Q = E[r rᵀ] - R - A R Aᵀ`` from the
    residual ``r = w + ε' - A ε``, and ``P1 = Cov(x̃_1) - R``, both floored to stay PD.
    Consistent, but noisy at small samples and under strong feedback.

    Parameters and returns as :func:`naive_fit`.
    """
    t0 = time.perf_counter()
    N, K, nu = actions.shape
    nx = observations.shape[2]
    T = N * K
    Z = _regressors(observations[:, :-1], actions)
    X1 = observations[:, 1:].reshape(T, nx)
    F = feedback_gains(observations, actions, regularization)
    M = Z.T @ Z / T
    M[:nx, :nx] -= R
    M[:nx, nx : nx + nu] -= R @ F.mean(axis=0).T
    M[:nx, :nx] += regularization * np.eye(nx)
    events: list[str] = []
    Theta = _solve_right(M, X1.T @ Z / T, T, events, "bcls")
    A, B, c = Theta[:, :nx], Theta[:, nx : nx + nu], Theta[:, -1]
    res = X1 - Z @ Theta.T
    Q = floor_eigenvalues(res.T @ res / T - R - A @ R @ A.T, min_variance)
    m1, P1 = initial_sample_moments(observations[:, 0], -R, min_variance)
    return _closed_form_result(A, B, c, Q, m1, P1, "bcls", R, observations, actions, t0, with_loglik, events)


# -- EM ----------------------------------------------------------------------------------------


def em_mstep(states: LatentStates, actions, min_variance=1e-6, regularization=1e-6, events: list | None = None):
    """Return ``(A, B, c, Q, m1, P1)`` maximising the expected complete-data log-likelihood.

    Shumway–Stoffer with known inputs: ``Θ = [A B c] = S_x'z S_zz⁻¹`` from the smoothed
    moments (``E[x_k x_kᵀ] = m mᵀ + P_k``, ``E[x_{k+1} x_kᵀ] = m' mᵀ + P_{k+1,k}``), ``Q`` the
    expected residual covariance, ``m1``, ``P1`` the moments of the smoothed ``x_1``.

    Parameters
    ----------
    states : LatentStates
    actions : array [N, K, nu]
    events : list, optional
        Receives a sentence if the normal equations are singular (pseudo-inverse fallback).
    """
    m = states.means
    N, K, nu = actions.shape
    nx = m.shape[2]
    T = N * K
    Z = _regressors(m[:, :-1], actions)
    X1 = m[:, 1:].reshape(T, nx)
    Szz = Z.T @ Z / T
    Szz[:nx, :nx] += states.covs[:K].sum(axis=0) * (N / T)
    Sxz = X1.T @ Z / T
    Sxz[:, :nx] += states.cross_covs.sum(axis=0) * (N / T)
    Sxx = X1.T @ X1 / T + states.covs[1:].sum(axis=0) * (N / T)
    Theta = _solve_normal(Szz, Sxz, nx + nu, regularization, T, events, "latent-em M-step")
    # Q = E[(x' - Θz)(x' - Θz)ᵀ] at the maximiser Θ = Sxz Szz⁻¹.
    Q = floor_eigenvalues(Sxx - Theta @ Sxz.T - Sxz @ Theta.T + Theta @ Szz @ Theta.T, min_variance)
    m1, P1 = initial_sample_moments(m[:, 0], states.covs[0], min_variance)
    return Theta[:, :nx], Theta[:, nx : nx + nu], Theta[:, -1], Q, m1, P1


def em_fit(observations, actions, R, init: IdentifiedModel, max_iterations=3000, tolerance=2e-4,
           min_variance=1e-6, regularization=1e-6) -> IdentifiedModel:
    """Return the latent-state maximum-likelihood model found by EM (SPEC §2.5).

    Each iteration smooths all rollouts at once with the current model (one call of
    :func:`emgps_casadi.inference.kalman_smoother`) and applies :func:`em_mstep`. Converged
    means EM's own criterion: an iteration gained between 0 and ``tolerance`` nats. A fall
    of the log-likelihood (the eigenvalue floor can cost EM its monotonicity) stops it
    unconverged, and so does the cap; both are recorded in ``events``, and the best model
    visited is returned. The history is the log-likelihood of every model visited.

    Parameters
    ----------
    observations : array [N, K+1, nx]
    actions : array [N, K, nu]
    R : array [nx, nx]
        Known measurement covariance (positive definite).
    init : IdentifiedModel
        Starting point (e.g. :func:`naive_fit`, or the previous iteration's model).
    max_iterations : int
        The cap on EM iterations (reported as ``iteration_cap``).
    tolerance : float
        Nats of gain per iteration below which EM has converged.
    """
    t0 = time.perf_counter()
    params = (init.A, init.B, init.c, init.Q, init.x1_mean, init.x1_cov)
    history: list[float] = []
    events: list[str] = []
    best = (-np.inf, params)
    converged = False
    for it in range(max_iterations + 1):
        states = smooth_states(*params, R, observations, actions)
        history.append(float(states.loglik.sum()))
        if history[-1] > best[0]:
            best = (history[-1], params)
        if it > 0:
            gain = history[-1] - history[-2]
            # A fall at rounding level (relative 1e-12) is no fall.
            if gain < -1e-12 * abs(history[-2]):
                _event(events, f"latent-em: the log-likelihood fell by {-gain:.3g} nats at iteration {it} "
                               "(the eigenvalue floor of Q or P1); stopped unconverged, kept the best model")
                break
            if gain < tolerance:
                converged = True
                break
        if it == max_iterations:
            _event(events, f"latent-em: stopped at the iteration cap max_iterations = {max_iterations} "
                           f"before the gain fell below tolerance = {tolerance:g} nats")
            break
        params = em_mstep(states, actions, min_variance, regularization, events)
    ll, (A, B, c, Q, m1, P1) = best
    return IdentifiedModel(
        A=A, B=B, c=c, Q=Q, x1_mean=m1, x1_cov=P1, method="latent-em", n_iter=len(history) - 1,
        loglik=ll, history=np.asarray(history), converged=converged, wall_time=time.perf_counter() - t0,
        events=merge_events(events), iteration_cap=int(max_iterations),
    )


# -- IPOPT -------------------------------------------------------------------------------------

MU_INIT = 1e-4
"""IPOPT's initial barrier parameter (its default 0.1). Every fit after a loop's first starts from the
previous iteration's model, near the optimum, where the default barrier first pushes the iterate away
from it: on four successive warm-started point-mass fits (K = 30, 10 to 40 rollouts) 1e-4 took 36, 29,
22, 16 IPOPT iterations against 47, 31, 24, 78, at log-likelihoods equal to 1e-10 relative (1e-3 and
1e-6 gave the same)."""


@lru_cache(maxsize=8)
def _solver(nx: int, nu: int, K: int, N: int, measurement_variance: tuple, max_iterations: int, tolerance: float,
            hessian: str = "adjoint"):
    """Return IPOPT on ``-(loglik + log prior(Q)) / (N (K+1))`` with an exact Hessian, built once per shape.

    The parameters are ``(vec X̃, vec U, a, b)``, the last two the prior's coefficients
    (:func:`~.likelihood.process_noise_prior_coefficients`; ``0, 0`` for none), so one solver serves
    every prior strength. The objective and its gradient are the graph's; the Hessian is the
    second-order adjoint of :mod:`.identification_hessian` (the same to rounding, several times
    faster than casadi's own of the graph, which ``hessian="casadi"`` selects for comparison).
    """
    f = identification_loglik_function(nx, nu, K, N, np.diag(measurement_variance))
    prior = process_noise_log_prior_function(nx, nu)
    theta = ca.MX.sym("theta", identification_layout(nx, nu).size)
    Xm = ca.MX.sym("X_measured", nx, (K + 1) * N)
    U = ca.MX.sym("U", nu, K * N)
    a, b = ca.MX.sym("a"), ca.MX.sym("b")
    p = ca.vertcat(ca.vec(Xm), ca.vec(U), a, b)
    # Per-measurement scaling, so IPOPT's tolerance means the same for every data size.
    obj = -(f(theta, Xm, U) + prior(theta, a, b)) / (N * (K + 1))
    opts = {
        "ipopt.print_level": 0, "print_time": False, "ipopt.sb": "yes",
        "ipopt.max_iter": int(max_iterations), "ipopt.tol": float(tolerance),
        "ipopt.hessian_approximation": "exact", "ipopt.mu_init": MU_INIT,
    }
    if hessian == "adjoint":
        opts["hess_lag"] = IdentificationHessLag(nx, nu, K, N, measurement_variance)
    elif hessian != "casadi":
        raise ValueError(f"hessian must be 'adjoint' or 'casadi', got {hessian!r}")  # a programming error
    try:
        solver = ca.nlpsol("identify", "ipopt", {"x": theta, "p": p, "f": obj}, opts)
        solver.hess_lag = opts.get("hess_lag")  # the callback must live as long as the solver
        return solver
    except RuntimeError as err:
        raise RuntimeError(f"latent-ipopt identification: building the NLP failed at K={K}, N={N}: {err}") from err


def ipopt_fit(observations, actions, R, init: IdentifiedModel, max_iterations=500, tolerance=1e-8,
              min_variance=1e-6, regularization=1e-6, process_noise_prior=(0.0, 0.0)) -> IdentifiedModel:
    """Return the latent-state maximum-likelihood model found by IPOPT (SPEC §2.5).

    Maximises the Kalman likelihood of :func:`~emgps_casadi.dynamics.likelihood.identification_loglik_function`
    over ``θ`` with IPOPT and its exact Hessian, starting from ``init``; the Cholesky diagonals
    are bounded by ``√min_variance``. The returned log-likelihood is recomputed with the
    numeric smoother. ``converged`` is IPOPT's own verdict (``success``). If the solve ends
    below its starting point, or IPOPT raises, the starting point is returned, labelled with
    *its* method, and ``events`` says so (with IPOPT's error).

    Parameters
    ----------
    observations : array [N, K+1, nx]
    actions : array [N, K, nu]
    R : array [nx, nx]
        Known measurement covariance.
    init : IdentifiedModel
    max_iterations : int
        IPOPT's ``max_iter`` (reported as ``iteration_cap``).
    tolerance : float
        IPOPT's ``tol`` on the per-measurement objective.
    regularization : float
        Unused (the likelihood needs none); accepted for a uniform signature.
    process_noise_prior : (a, b)
        Coefficients of an inverse-Wishart log prior ``−½ a log det Q − ½ b tr Q⁻¹`` on the pooled
        process noise (:func:`~.likelihood.process_noise_prior_coefficients`); ``(0, 0)``: none,
        the maximum-likelihood fit. With a prior the fit is the MAP, and the test that the solve
        did not lose ground compares likelihood plus prior.
    """
    t0 = time.perf_counter()
    observations = np.asarray(observations, dtype=float)
    actions = np.asarray(actions, dtype=float)
    N, K, nu = actions.shape
    nx = observations.shape[2]
    noise = tuple(float(v) for v in np.diag(R))
    solver = _solver(nx, nu, K, N, noise, int(max_iterations), float(tolerance))
    Xm, U = pack_identification_data(observations, actions)
    qa, qb = (float(v) for v in process_noise_prior)
    p = np.concatenate([Xm.reshape(-1, order="F"), U.reshape(-1, order="F"), [qa, qb]])
    lbx = theta_lower_bounds(nx, nu, min_variance)
    x0 = pack_theta(init.A, init.B, init.c, init.Q, init.x1_mean, init.x1_cov, min_variance)
    x0 = np.maximum(x0, lbx + 1e-3 * np.sqrt(min_variance))  # strictly inside the bounds
    events: list[str] = []
    try:
        sol = solver(x0=x0, p=p, lbx=lbx)
    except RuntimeError as err:
        # the start is a valid fit: keep it (below), with the error in the report
        sol = None
        status, n_iter, converged = "error", 0, False
        _event(events, f"latent-ipopt: IPOPT raised an error ({' '.join(str(err).split())})", logging.WARNING)
    if sol is not None:
        stats = solver.stats()
        status, n_iter = str(stats["return_status"]), int(stats["iter_count"])
        converged = bool(stats["success"])
        if not converged:
            _event(events, f"latent-ipopt: IPOPT stopped unconverged ({status}) after {n_iter} iterations "
                           f"(cap {int(max_iterations)})")
        elif status != "Solve_Succeeded":
            _event(events, f"latent-ipopt: IPOPT met only its acceptable tolerance ({status})")
    theta = np.full(x0.shape, np.nan) if sol is None else np.asarray(sol["x"], dtype=float).reshape(-1)
    ll0 = model_loglik(init, R, observations, actions)  # init may come from other data
    prior0 = process_noise_log_prior(floor_eigenvalues(init.Q, min_variance), qa, qb)
    ll, prior1 = -np.inf, 0.0
    fell_back = False
    if np.all(np.isfinite(theta)):
        A, B, c, Q, m1, P1 = unpack_theta(theta, nx, nu)
        model = IdentifiedModel(
            A=A, B=B, c=c, Q=floor_eigenvalues(Q, min_variance), x1_mean=m1,
            x1_cov=floor_eigenvalues(P1, min_variance), method="latent-ipopt", n_iter=n_iter, loglik=np.nan,
            history=np.zeros(0), converged=converged, wall_time=0.0,
        )
        ll = model_loglik(model, R, observations, actions)
        prior1 = process_noise_log_prior(model.Q, qa, qb)
    if not ll + prior1 >= ll0 + prior0:
        # A failed solve must not lose ground: return the start, under its own name.
        what = "log-likelihood" if qa == qb == 0 else "log-likelihood + log prior"
        _event(events, f"latent-ipopt: the solve ({status}) ended below its starting point "
                       f"({what} {ll + prior1:.6g} < {ll0 + prior0:.6g}); kept the start, a {init.method} fit",
               logging.WARNING)
        model = init._replace(n_iter=n_iter, converged=False)
        ll, fell_back = ll0, True
    return model._replace(
        loglik=ll, history=np.array([ll0, ll]), wall_time=time.perf_counter() - t0,
        events=(init.events if fell_back else ()) + tuple(events), iteration_cap=int(max_iterations),
    )


# -- dispatch ----------------------------------------------------------------------------------


def identify(observations, actions, settings, init: IdentifiedModel | None = None) -> IdentifiedModel:
    """Return the pooled time-invariant model of the state dynamics by ``settings.method``.

    Parameters
    ----------
    observations : array [N, K+1, nx]
        Measured states of all rollouts to pool (current iteration and buffer).
    actions : array [N, K, nu]
    settings : DynamicsSettings
    init : IdentifiedModel, optional
        Starting point of the iterative methods (default: the naive fit). Passing the previous
        iteration's model makes EM and IPOPT much faster.

    Returns
    -------
    IdentifiedModel
        ``method`` is the method that produced it, which differs from ``settings.method``
        only when ``events`` says why.

    Notes
    -----
    With ``ϖ = 0`` the states are observed exactly and every method reduces to the naive fit,
    which is then the maximum-likelihood estimate: it is run and labelled ``"naive"``.
    """
    observations = np.asarray(observations, dtype=float)
    actions = np.asarray(actions, dtype=float)
    nx = observations.shape[2]
    s = settings
    kw = dict(min_variance=s.min_variance, regularization=s.regularization)
    if s.noise_free:
        # R = 0 would make the Kalman filter singular; the exact-state ML fit is the LS fit.
        model = naive_fit(observations, actions, s.min_variance * np.eye(nx), **kw)
        if s.method == "naive":
            return model
        note = f"{s.method}: measurement_variance = 0, so the states are exact and least squares is the " \
               "maximum-likelihood fit; ran the naive fit"
        return model._replace(events=model.events + (note,))
    R = s.measurement_covariance(nx)
    if s.method == "naive":
        return naive_fit(observations, actions, R, **kw)
    if s.method == "bcls":
        return bcls_fit(observations, actions, R, **kw)
    if init is None:
        init = naive_fit(observations, actions, R, with_loglik=False, **kw)
    if s.method == "latent-em":
        return em_fit(observations, actions, R, init, s.max_iterations, s.tolerance, **kw)
    prior = process_noise_prior_coefficients(s.process_noise_prior_strength, s.process_noise_prior_scale, nx)
    return ipopt_fit(observations, actions, R, init, s.ipopt_max_iterations, s.ipopt_tolerance,
                     process_noise_prior=prior, **kw)
