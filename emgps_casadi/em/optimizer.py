"""EM trajectory optimisation of local controllers (Problem I, SPEC §5–7).

One EM iteration on a fitted model: the closed loop under ``θ^i`` (SPEC §3), the Kalman
smoother on the observation problem of the chosen mode (SPEC §4, §6), the IPOPT M-step with
the exact Hessian (SPEC §5), and the covariance update (SPEC §7). :meth:`EMTrajectoryOptimizer.fit`
iterates on a fixed model; :meth:`EMTrajectoryOptimizer.run` is the real loop, which re-samples
the system and refits the dynamics every iteration.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from dataclasses import dataclass, field

import numpy as np

from ..controllers import LinearGaussianController
from ..costs import QuadraticCost, QuadraticExpansion, TestedAction, expand_along, with_tested_action_penalty
from ..inference import closed_loop, expected_moments, filter_hessian, kalman_smoother
from .closed_form import action_moments
from .cost_to_go import predicted_cost_to_go
from .information import information_update
from .mstep import mstep_solver
from .observations import ObservationProblem, make_observations, resample
from .settings import EMSettings
from .stagewise import stagewise_levenberg_marquardt
from .steps import levenberg_marquardt, mean_centred_blocks, mean_centred_coordinates
from ..errors import UsageError

log = logging.getLogger(__name__)


@dataclass
class EMIteration:
    """What one EM iteration did (one entry of the history)."""

    iteration: int
    loglik: float
    """``L_{θ^i}(Y)`` (plus the log prior of θ, if any) before the iteration; with
    ``step_rule="newton"`` at the planning noise ``Σ = chol_floor² I``."""
    loglik_new: float
    """``L_{θ^{i+1}}(Y)`` on the same ``Y`` (and the same ``Σ``); ``loglik_new ≥ loglik`` always."""
    aux_before: float
    """``𝓛(θ^i, θ^i)``."""
    aux_after: float
    """``𝓛(θ^{i+1}_M, θ^i)`` at the M-step's solution (``"newton"``: at the step taken)."""
    predicted_cost: float
    """Predicted cost-to-go of ``θ^{i+1}`` under the model (closed form)."""
    trace_sum_before: float
    """``Σ_k tr Σ_k^i``."""
    trace_sum: float
    """``Σ_k tr Σ_k^{i+1}``."""
    covariance_update: str
    accepted: bool | None = None
    """Whether the information update was taken (``None`` for other updates)."""
    step: float | None = None
    """Fraction of the information update kept after backtracking (1 = all of it)."""
    info_eigenvalues: list | None = None
    """Eigenvalues (real parts) of the raw ``𝓘_Σ``."""
    aux_mstep: float | None = None
    """``𝓛`` at the M-step's raw solution, before any safeguard (ECM: ``≥ aux_before``); ``None`` when
    the ``"newton"`` rule did not need the EM step."""
    step_rule: str | None = None
    """The step rule of the settings that made this iteration (:attr:`EMSettings.step_rule`; the optimizer
    always sets it, ``None`` only in a record built by hand)."""
    newton: dict | None = None
    """``"newton"``: the decision (``"newton"`` or the ``"em"`` fallback), both likelihoods (the EM
    step's ``None`` when Newton rose and it was not run), the damping, step counts."""
    events: list = field(default_factory=list)
    """Every safeguard that fired this iteration, in one line each (none: an empty list)."""
    solver: dict = field(default_factory=dict)
    """IPOPT's status, iteration count and time of the M-step."""
    seconds: dict = field(default_factory=dict)
    """Wall time of the M-step NLP build (first call per shape), E-step, M-step (with the first
    build of the likelihood's Hessian graph) and covariance update."""


class EMHistory(list):
    """A list of :class:`EMIteration` with column access: ``history.column("loglik")``."""

    def column(self, name: str) -> np.ndarray:
        return np.array([getattr(it, name) for it in self])

    def to_dicts(self) -> list[dict]:
        return [dataclasses.asdict(it) for it in self]


class EMTrajectoryOptimizer:
    """Optimises linear-Gaussian controllers by EM on a fitted model (SPEC §5–7).

    Parameters
    ----------
    cost : QuadraticCost, or any cost of the task protocol (``stage_costs``, ``expand``)
        The task's cost (the ``quadratic`` mode and the predicted cost-to-go use it); one that is
        not quadratic is expanded along the mean trajectory of the controller each :meth:`fit`
        starts from (SPEC §12). :meth:`fit` takes a condition's own cost too.
    settings : EMSettings, optional
    cost_channel : "linear" | "exp"
        The transform of the cost the model's output row carries (what the dynamics fit used).
    tested_action : TestedAction, optional
        The action the task's success test looks at (:meth:`~emgps_casadi.tasks.System.tested_action`):
        with ``settings.tested_action_weight > 0`` EM's objective adds the penalty on it
        (:class:`~emgps_casadi.costs.TestedActionPenalty`); the predicted cost-to-go stays the task's.

    The model's ``measurement_variance`` (the variance of the noise on the states the controller
    acts on) enters the closed loop as action noise ``F diag(ϖ) Fᵀ`` unless
    ``settings.noise_aware`` is off.
    """

    def __init__(self, cost, settings: EMSettings | None = None, cost_channel: str = "linear",
                 tested_action: TestedAction | None = None):
        self.cost = cost
        self.settings = EMSettings() if settings is None else settings
        self.cost_channel = cost_channel
        self.tested_action = tested_action
        if self.settings.tested_action_weight:
            with_tested_action_penalty(cost, tested_action, self.settings.tested_action_weight)  # refuse early

    # -- one fixed model ---------------------------------------------------------------------
    def problem(self, model, y=None, cost=None, controller=None, m1=None) -> ObservationProblem:
        """Return the observation problem of the configured mode on ``model`` (SPEC §6).

        A cost that is not quadratic is expanded along ``controller``'s mean trajectory on
        ``model`` from ``m1`` (SPEC §12).
        """
        s = self.settings
        cost = with_tested_action_penalty(self.cost if cost is None else cost, self.tested_action,
                                          s.tested_action_weight)
        if not s.noise_aware:
            model = model.replace(measurement_variance=0.0)
        if s.mode == "quadratic" and not isinstance(cost, (QuadraticCost, QuadraticExpansion)):
            if controller is None:
                raise UsageError("problem: a cost that is not quadratic needs the controller to expand it along")
            cost = expand_along(cost, model, controller, m1)
        return make_observations(s.mode, model, cost, y, self.cost_channel, s.cost_weight)

    def fit(self, model, controller0: LinearGaussianController, y=None, m1=None, P1=None, *, iterations: int,
            rng: np.random.Generator | None = None, cost=None):
        """Return ``(controller, history)`` after ``iterations`` EM iterations on a fixed ``model``.

        Parameters
        ----------
        model : TVLGModel with the cost channel as output (``ny = 1``)
        controller0 : the initial ``θ^0``; its Cholesky diagonal is raised to ``chol_floor``
        y : [N, K, 1] the rollouts' cost channel (needed by ``mode="data"``)
        m1, P1 : initial-state mean and covariance (default: the model's)
        iterations : EM iterations
        rng : generator of the ``simulated`` mode (default: seeded by ``settings.seed``)
        cost : this fit's cost (a condition's own; default: the optimizer's), expanded once along
            ``controller0``'s mean trajectory if it is not quadratic (SPEC §12)
        """
        if (controller0.K, controller0.nx, controller0.nu) != (model.K, model.nx, model.nu):
            raise UsageError(
                f"controller0 (K, nx, nu) = {(controller0.K, controller0.nx, controller0.nu)} does not match "
                f"the model's {(model.K, model.nx, model.nu)}"
            )
        m1 = np.asarray(model.x1_mean if m1 is None else m1, dtype=float)
        P1 = np.asarray(model.x1_cov if P1 is None else P1, dtype=float)
        rng = np.random.default_rng(self.settings.seed) if rng is None else rng
        cost = self.cost if cost is None else cost
        problem = self.problem(model, y, cost, controller0, m1)
        controller = self._floored(controller0)
        history = EMHistory()
        state: dict = {}
        for i in range(iterations):
            if problem.resample:
                problem = resample(problem, controller, rng, m1, P1)
            controller, record = self.iterate(problem, controller, m1, P1, model, state, cost)
            record.iteration = i
            history.append(record)
        return controller, history

    def _floored(self, controller: LinearGaussianController) -> LinearGaussianController:
        chol = controller.chol.copy()
        idx = np.arange(controller.nu)
        chol[:, idx, idx] = np.maximum(chol[:, idx, idx], self.settings.chol_floor)
        return controller.with_params(chol=chol)

    def iterate(self, problem: ObservationProblem, controller: LinearGaussianController, m1, P1, model=None,
                state: dict | None = None, cost=None):
        """Return ``(θ^{i+1}, record)`` of one EM iteration on ``problem`` from ``θ^i = controller``.

        ``state`` carries what one iteration hands the next (the Newton damping); :meth:`fit`
        passes the same dict to every iteration.
        """
        s = self.settings
        state = {} if state is None else state
        pm, Y = problem.model, problem.y
        K, nx, nu, ny = pm.K, pm.nx, pm.nu, pm.ny
        t0 = time.perf_counter()
        newton_rule = s.step_rule == "newton"
        tol = s.newton_fallback_tol if newton_rule else s.ipopt_tolerance
        solver = mstep_solver(K, nx, nu, ny, s.latent, s.iw_prior_dof, s.iw_prior_scale, tol, s.ipopt_max_iterations)
        t_build = time.perf_counter() - t0  # the M-step NLP, built on the first call per shape
        executed = controller
        if newton_rule:
            # plan (F, e) with Σ held at the noise the controller converges to (SPEC §7b): held, so a
            # gain cannot hide F ϖ Fᵀ in Σ; at the floor, so a large exploration Σ does not bias
            # the risk-seeking log E exp(-T·cost) towards variance (measured: with Σ = 0.5 I held
            # from the drift start, 15 iterations stayed at +400 %; at the floor they reach the optimum)
            controller = controller.with_params(chol=np.broadcast_to(s.chol_floor * np.eye(nu), (K, nu, nu)).copy())
        theta_i = controller.to_theta()
        events: list[str] = []

        # -- E-step (SPEC §4) ----------------------------------------------------------------
        t0 = time.perf_counter()
        sm = kalman_smoother(closed_loop(pm, controller), Y, m1, P1)
        moments = expected_moments(sm, Y)
        if s.latent == "state":
            params = solver.params(pm, moments)
        else:
            params = solver.params(pm, action_moments=action_moments(pm, controller, moments))
        L0 = float(np.sum(sm.loglik)) + solver.log_prior(theta_i)
        t_e = time.perf_counter() - t0

        seen: dict[bytes, float] = {}
        filter_loglik = filter_hessian(K, nx, nu, ny).loglik  # the Newton Hessian's own filter, compiled

        def L(theta):
            # memoised: the accepted candidate's likelihood is also the record's loglik_new
            key = theta.tobytes()
            if key not in seen:
                c = LinearGaussianController.from_theta(theta, K, nx, nu)
                seen[key] = filter_loglik(c, pm, Y, m1, P1) + solver.log_prior(theta)
            return seen[key]

        seen[theta_i.tobytes()] = L0

        # -- M-step (SPEC §5): the full one ("paper"), or Σ held and Newton on (F, e) (SPEC §7b)
        t0 = time.perf_counter()
        aux0 = solver.objective(theta_i, params)
        tr_i = np.sum(executed.chol**2, axis=(1, 2))
        bound = tr_i if (s.covariance_update == "trace-constrained" and not newton_rule) else None

        def em_step():
            theta_m, stats = solver.solve(theta_i, params, s.chol_floor, fix_covariance=newton_rule, trace_bound=bound)
            aux_raw = float(stats["objective"])
            if not np.isfinite(aux_raw) or aux_raw < aux0:
                # EM's guarantee needs 𝓛(θ^{i+1}) ≥ 𝓛(θ^i); never take a step that lowers it.
                # At convergence the gain is at rounding level, and keeping θ^i is the answer.
                if not np.isfinite(aux_raw) or aux0 - aux_raw > 1e-8 * max(1.0, abs(aux0)):
                    events.append(f"mstep-rejected: 𝓛 fell from {aux0:.6g} to {aux_raw:.6g} ({stats['status']}); "
                                  "kept θ^i")
                    log.warning("M-step did not improve the auxiliary function (%s); keeping θ^i", stats["status"])
                theta_m, stats["objective"] = theta_i.copy(), aux0
            elif not stats.get("success", True):
                # an IPOPT solve that stopped early but raised 𝓛 is kept (EM only needs a rise), and said
                events.append(f"mstep-unconverged: IPOPT stopped with {stats['status']} after {stats.get('iterations')} "
                              f"iterations; 𝓛 rose from {aux0:.6g} to {aux_raw:.6g}, step kept")
            return theta_m, stats, aux_raw

        newton_info = None
        if newton_rule:
            theta_m, newton_info, em = self._newton(problem, solver, theta_i, L, L0, em_step, m1, P1, state, events)
            if em is None:  # Newton rose: the EM step was not needed
                stats = {"status": "not run (Newton rose)", "success": True, "iterations": 0, "seconds": 0.0,
                         "objective": solver.objective(theta_m, params)}
                aux_raw = None
            else:
                stats, aux_raw = em
        else:
            theta_m, stats, aux_raw = em_step()
        t_m = time.perf_counter() - t0

        # -- covariance update (SPEC §7) -----------------------------------------------------------
        t0 = time.perf_counter()
        accepted = step = eig = None
        theta_new = theta_m
        if newton_rule:
            # Σ_k ← max(floor, sigma_shrink·U_k): the expected cost falls as Σ does, so every
            # unbiased update sends Σ to the floor; the bound keeps exploration for the next fit
            shrunk = self._floored(executed.with_params(chol=executed.chol * s.sigma_shrink))
            theta_new = LinearGaussianController.from_theta(theta_m, K, nx, nu).with_params(chol=shrunk.chol).to_theta()
        elif s.covariance_update == "information":
            theta_new, accepted, step, eig = self._information_step(problem, solver, params, theta_i, theta_m, L0, L,
                                                                    m1, P1, events)
        t_c = time.perf_counter() - t0

        new = LinearGaussianController.from_theta(theta_new, K, nx, nu)
        L1 = L(theta_m) if newton_rule else L(theta_new)
        tr_new = float(np.sum(new.chol**2))
        if s.covariance_update == "information" and tr_new > float(tr_i.sum()) * (1 + 1e-9) + 1e-12:
            events.append(f"theorem-VI.4: Σ_k tr Σ_k grew from {tr_i.sum():.6g} to {tr_new:.6g}")
        # the prediction always sees the measurement noise of the states the controller acts on
        pred_model = pm if model is None else model
        record = EMIteration(
            iteration=0,
            loglik=L0,
            loglik_new=L1,
            aux_before=aux0,
            aux_after=float(stats["objective"]),
            aux_mstep=aux_raw,
            predicted_cost=predicted_cost_to_go(pred_model, new, self.cost if cost is None else cost, m1, P1),
            trace_sum_before=float(tr_i.sum()),
            trace_sum=tr_new,
            covariance_update=s.covariance_update,
            step_rule=s.step_rule,
            accepted=accepted,
            step=step,
            info_eigenvalues=None if eig is None else [float(v) for v in eig],
            newton=newton_info,
            events=events,
            solver={k: stats[k] for k in ("status", "success", "iterations", "seconds")},
            seconds={"build": t_build, "estep": t_e, "mstep": t_m, "covariance": t_c},
        )
        return new, record

    def _newton(self, problem, solver, theta_i, L, L0, em_step, m1, P1, state, events):
        """Return ``(θ, info, em)``: damped Newton on ``(F, e)``, the EM step if Newton does not rise (SPEC §7b).

        ``em`` is ``None`` when Newton raised ``L``, else ``(stats, aux_raw)`` of the EM step
        ``em_step()`` it fell back to. Levenberg–Marquardt accepts only steps that raise ``L``,
        so ``L`` never falls; the EM step (monotone by the ECM guarantee) is run only when
        Newton is stuck at ``θ^i``: in the full study Newton rose in every one of 216 iterations,
        while the EM step's IPOPT solve hit its iteration cap in 33 of them (8 s each).
        """
        s = self.settings
        pm, Y = problem.model, problem.y
        hess = filter_hessian(pm.K, pm.nx, pm.nu, pm.ny)
        index = np.setdiff1d(np.arange(theta_i.size), solver.sigma_index)  # F and e of every step

        def grad_hess(theta):
            # the prior acts on Σ only, which is held: it shifts L, not its (F, e) derivatives
            try:
                L, g, H = hess(theta, pm, Y, m1, P1, index=index)
            except RuntimeError as err:
                # an evaluation fails only on bad input, never on a numerical condition: no fallback
                raise RuntimeError(f"Newton step (Hessian of L_θ(Y)) failed at K={pm.K}: {err}") from err
            return L + solver.log_prior(theta), g, H

        def stage_model(theta):
            try:
                sm = hess.stage_model(theta, pm, Y, m1, P1, local=index[index < hess.p])
            except RuntimeError as err:
                raise RuntimeError(f"Newton step (stage-wise model of L_θ(Y)) failed at K={pm.K}: {err}") from err
            return sm._replace(L=sm.L + solver.log_prior(theta))

        stagewise = s.newton_solver == "stagewise"
        coordinates = (None,)
        if s.newton_coordinates != "raw":
            centre = mean_centred_blocks if stagewise else mean_centred_coordinates
            centred = centre(pm.Ad, pm.Bd, pm.cd, m1, pm.nx, pm.nu)
            coordinates = (centred,) if s.newton_coordinates == "mean-centred" else (centred, None)
        t0 = time.perf_counter()
        if stagewise:  # O(K) by the Riccati recursion (em/stagewise.py)
            res = stagewise_levenberg_marquardt(theta_i, index, stage_model, L, state.get("mu", s.newton_damping),
                                                s.newton_steps, coordinates=coordinates, grad_tol=s.newton_gradient_tol)
        else:
            res = levenberg_marquardt(theta_i, index, grad_hess, L, state.get("mu", s.newton_damping), s.newton_steps,
                                      coordinates=coordinates, grad_tol=s.newton_gradient_tol)
        if res.stopped == "no-rise":
            # converged (no rise left): the next iteration starts from the initial damping again
            res = res._replace(mu=s.newton_damping)
        state["mu"] = res.mu
        decision, theta, em, L_em = "newton", res.theta, None, None
        if not res.loglik > L0:
            theta_em, stats, aux_raw = em_step()
            em, L_em = (stats, aux_raw), L(theta_em)
            if L_em > res.loglik:
                decision, theta = "em", theta_em
                events.append(f"newton-fallback: Newton reached L = {res.loglik:.8g}, the EM step {L_em:.8g}")
        info = {"decision": decision, "loglik_newton": res.loglik, "loglik_em": L_em, "mu": res.mu,
                "hessians": res.hessians,
                "accepted_steps": sum(1 for st in res.steps if st["accepted"]), "tries": len(res.steps),
                "stopped": res.stopped, "final_grad_norm": res.grad_norm,
                # per accepted step, the coordinates it was taken in (0: the first of ``coordinates``)
                "coordinates": [st["coordinates"] for st in res.steps if st["accepted"]],
                # per Hessian: the scaled gradient's norm and the scaled Hessian's condition (the flat directions)
                "grad_norm": list(dict.fromkeys(st["grad_norm"] for st in res.steps)),
                "condition": list(dict.fromkeys(st["condition"] for st in res.steps)),
                "seconds": time.perf_counter() - t0}
        return theta, info, em

    def _information_step(self, problem, solver, params, theta_i, theta_m, L0, L, m1, P1, events):
        """Apply ``σ ← clip(𝓘_Σ) σ^i`` on top of the M-step, with the SPEC §7 safeguards.

        The candidate is accepted if its likelihood does not fall below ``L(θ^i)``. Otherwise
        its ``σ`` backs off towards the M-step's (``F`` and ``e`` stay at the M-step's, which
        EM guarantees not to lower ``L``), in ``backtracking_steps`` halvings; if none is
        admissible, the M-step's ``Σ`` is kept. Theorem VI.4 (``Σ tr Σ`` non-increasing) holds for
        the clipped update but not for a back-off; the optimizer checks it every iteration.
        """
        s = self.settings
        pm, Y = problem.model, problem.y
        K, nx, nu, ny = pm.K, pm.nx, pm.nu, pm.ny
        sig_idx = solver.sigma_index
        H_aux = solver.hessian(theta_m, params)
        try:
            H_obs = filter_hessian(K, nx, nu, ny)(theta_i, pm, Y, m1, P1)[2][:, sig_idx]
        except RuntimeError as err:
            raise RuntimeError(f"information update (Hessian of L_θ(Y)) failed at K={K}: {err}") from err
        H_obs = H_obs + solver.prior_hessian(theta_i)[:, sig_idx]
        upd = information_update(H_aux, H_obs, sig_idx, theta_i[sig_idx])
        if upd.singular_directions:
            events.append(f"information-update: {upd.singular_directions} directions without information left unchanged")
        cand = theta_m.copy()
        cand[sig_idx] = upd.sigma
        diag = solver.diag_index

        def admissible(theta):
            return np.all(theta[diag] >= s.chol_floor * (1 - 1e-12)) and L(theta) >= L0

        if admissible(cand):
            return cand, True, 1.0, upd.raw_eigenvalues
        alpha = 1.0
        for _ in range(s.backtracking_steps):
            alpha *= 0.5
            blend = theta_m.copy()
            blend[sig_idx] = alpha * cand[sig_idx] + (1 - alpha) * theta_m[sig_idx]
            if admissible(blend):
                events.append(f"information-update-backtracked: kept {alpha:g} of it")
                return blend, False, alpha, upd.raw_eigenvalues
        events.append("information-update-rejected: kept the M-step's Σ")
        return theta_m, False, 0.0, upd.raw_eigenvalues

    # -- the real loop -------------------------------------------------------------------------
    def run(self, env, controller0, iterations: int, dynamics_settings=None, conditions=None,
            out_dir=None, progress: bool = False, on_iteration=None):
        """Return ``(controllers, records)`` of the real loop on ``env`` (see :func:`~.loop.run_em_loop`).

        ``env`` is the true system, or a :class:`~emgps_casadi.config.Task` whose system
        (:func:`~emgps_casadi.tasks.system_of`) builds it. ``iterations`` has no default here: a
        task's count is ``Task.iterations``, the paper's ``I = 9`` is ``StudyConfig.em_iterations``.
        """
        from .loop import run_em_loop
        from ..config import Task

        if isinstance(env, Task):
            from ..tasks import system_of

            env = system_of(env).make_env()
        return run_em_loop(self, env, controller0, iterations, dynamics_settings, conditions, out_dir, progress,
                           on_iteration)
