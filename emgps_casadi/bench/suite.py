"""``emgps bench``: every stage of an EM-GPS iteration timed side by side in one run.

Sections (each a list of :class:`~.timing.Figure`):

- ``build``: the per-shape graphs, built in memory (the M-step NLP, the Newton Hessian's step
  derivatives, the identification NLP, the oracle NLP) and the symbolic smoother built and saved
  to, then loaded from, the disk cache (with its size);
- ``estep``: the NumPy smoother (what EM runs), the symbolic smoother (MX, SX, and the SX graph
  compiled to C) and pykalman on the same closed loop;
- ``mstep``: IPOPT with the exact Hessian against SciPy's conjugate gradients on
  finite-difference gradients (the authors' scripts) to the same objective;
- ``em``: the covariance update, one Newton Hessian three ways and the eigensystem a Newton step
  solves beside it, one whole EM iteration of each step rule;
- ``pipeline``: a dynamics fit, environment steps, one policy training, ``emgps reproduce --quick``;
- ``scaling``: E-step, M-step, fit and Newton Hessian against the horizon K and the rollouts N.
"""

from __future__ import annotations

import datetime
import os
import platform
import subprocess
import sys
import tempfile
import time
from importlib import metadata
from pathlib import Path

import casadi as ca
import numpy as np
import scipy.optimize

from ..controllers import LinearGaussianController, theta_step_layout
from ..dynamics import DynamicsFitter
from ..dynamics.identification import _solver as identification_solver, naive_fit
from ..dynamics.likelihood import pack_identification_data, pack_theta, theta_lower_bounds
from ..em import EMSettings, mstep_solver
from ..em.mstep import MStepSolver
from ..em.stagewise import diagonal_blocks, riccati_step
from ..em.steps import _scaled_system as scaled_newton_system
from ..inference import closed_loop, expected_loglik, expected_moments, kalman_filter, kalman_smoother
from ..inference.filter_hessian import FilterHessian
from ..inference.graphs import SymbolicInference
from ..policy import PolicyLearner, PolicySettings, targets_from_controllers
from ..rollouts import Trajectories, sample_rollouts
from ..tasks import system_of
from ..evaluation.yardsticks import _OracleNLP
from ..compiled_kernels import compiled
from ..files import git_revision
from .problems import em_problem
from .timing import Figure, measure, once

SCALING_K = (30, 100, 300)
SCALING_N = (10, 50, 200)
QUICK_K = (30, 100)
QUICK_N = (10, 50)


def machine() -> dict:
    """Return what the figures were measured on."""
    versions = {}
    for name in ("casadi", "numpy", "scipy", "torch", "scikit-learn"):
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:  # pragma: no cover
            versions[name] = None
    from ..compiled_kernels import compile_mode, compiler

    from ..platform_info import platform_summary

    return {"python": platform.python_version(), **platform_summary(), "versions": versions,
            "kernels": "interpreted" if compile_mode() == "off" or compiler() is None else "compiled"}


# -- builds --------------------------------------------------------------------------------------
def build_figures(K: int = 30, N: int = 10) -> list[Figure]:
    prob = em_problem(K, N)
    pm = prob.problem.model
    nx, nu, ny = pm.nx, pm.nu, pm.ny
    s = EMSettings()
    out = []
    t, _ = once(lambda: MStepSolver(K, nx, nu, ny, s.latent, s.iw_prior_dof, s.iw_prior_scale, s.ipopt_tolerance,
                                    s.ipopt_max_iterations))
    out.append(Figure("build.mstep", f"M-step NLP (IPOPT, K={K})", t, 1, 1))
    # the per-step kernels compiled into an empty kernel cache, then loaded from it (as every later process does)
    with tempfile.TemporaryDirectory() as tmp:
        before = os.environ.get("EMGPS_KERNEL_CACHE")
        os.environ["EMGPS_KERNEL_CACHE"] = tmp
        try:
            t_cold, _ = once(lambda: FilterHessian(K, nx, nu, ny, compile="now"))
            t_warm, _ = once(lambda: FilterHessian(K, nx, nu, ny, compile="now"))
        finally:
            if before is None:
                del os.environ["EMGPS_KERNEL_CACHE"]
            else:
                os.environ["EMGPS_KERNEL_CACHE"] = before
    t, _ = once(lambda: FilterHessian(K, nx, nu, ny, compile="never"))
    out += [Figure("build.filter_hessian", "Newton Hessian: per-step derivatives, compiled (empty cache)", t_cold, 1, 1,
                   "any K and N; once per machine and shape"),
            Figure("build.filter_hessian_cached", "Newton Hessian: per-step derivatives, loaded from the kernel cache",
                   t_warm, 1, 1),
            Figure("build.filter_hessian_interpreted", "Newton Hessian: per-step derivatives, interpreted", t, 1, 1)]
    noise = tuple(float(v) for v in np.broadcast_to(prob.dynamics.measurement_variance, (nx,)))
    t, _ = once(lambda: identification_solver.__wrapped__(nx, nu, K, N, noise, 500, 1e-8))
    out.append(Figure("build.identification", f"identification NLP (K={K}, N={N})", t, 1, 1, "per N"))
    t, _ = once(lambda: _OracleNLP(K, nx, nu))
    out.append(Figure("build.oracle", "exact-model optimum NLP", t, 1, 1))
    with tempfile.TemporaryDirectory() as cache:
        t, _ = once(lambda: SymbolicInference(K, nx, nu, ny, N=N, cache_dir=cache).smoother)
        size = sum(f.stat().st_size for f in Path(cache).iterdir())
        out.append(Figure("build.smoother_cold", "symbolic smoother: build and save", t, 1, 1,
                          f"cache file {size / 1e6:.2f} MB"))
        t, _ = once(lambda: SymbolicInference(K, nx, nu, ny, N=N, cache_dir=cache).smoother)
        out.append(Figure("build.smoother_warm", "symbolic smoother: load from the cache", t, 1, 1))
    return out


# -- E-step --------------------------------------------------------------------------------------
def _numpy_estep(prob):
    pm, Y, ctl = prob.problem.model, prob.problem.y, prob.controller
    sm = kalman_smoother(closed_loop(pm, ctl), Y, prob.model.x1_mean, prob.model.x1_cov)
    return expected_moments(sm, Y)


def estep_figures(repeat: int, K: int = 30) -> list[Figure]:
    """The smoother on one sequence (pykalman has no batch of sequences), then EM's E-step on N = 10."""
    prob = em_problem(K, 10)
    pm, ctl = prob.problem.model, prob.controller
    y1 = prob.problem.y[0]
    lg = closed_loop(pm, ctl)
    m1, P1 = prob.model.x1_mean, prob.model.x1_cov
    t_np, *_ = measure(lambda: kalman_smoother(lg, y1, m1, P1), repeat)
    si = SymbolicInference(K, pm.nx, pm.nu, pm.ny, N=1)
    args = si.inputs(ctl, pm, y1, m1, P1)
    t_sym, *_ = measure(lambda: si.smoother(*args), repeat)
    si_sx = SymbolicInference(K, pm.nx, pm.nu, pm.ny, N=1, construction="sx")
    t_sx, *_ = measure(lambda: si_sx.smoother(*args), repeat)
    # the whole unrolled SX graph as C (compiled once per machine and shape, then loaded from the kernel
    # cache): what compilation buys where the interpreter is not the cost, the graph's size is
    sx_compiled = compiled(si_sx.smoother)
    t_sxc, *_ = measure(lambda: sx_compiled(*args), repeat)
    how = "compiled" if sx_compiled is not si_sx.smoother else "interpreted (no compiler)"
    out = [Figure("estep.numpy", "smoother, NumPy (N = 1)", t_np, repeat, 1),
           Figure("estep.symbolic", "smoother, symbolic MX (N = 1)", t_sym, repeat, 1),
           Figure("estep.symbolic_sx", "smoother, symbolic SX (N = 1)", t_sx, repeat, 1,
                  f"{si_sx.smoother.n_instructions():,} instructions"),
           Figure("estep.symbolic_sx_compiled", f"smoother, symbolic SX {how} (N = 1)", t_sxc, repeat, 1,
                  f"{t_sx / t_sxc:.1f}× the interpreted SX")]
    try:
        import pykalman
    except ImportError:
        out.append(Figure("estep.pykalman", "smoother, pykalman (N = 1)", float("nan"), 0, 0, "not installed"))
    else:
        # pykalman has no process/measurement cross-covariance: the same matrices with S dropped
        kf = pykalman.KalmanFilter(
            transition_matrices=lg.A[:-1], observation_matrices=lg.C, transition_covariance=lg.Q[:-1],
            observation_covariance=lg.R, transition_offsets=lg.b[:-1], observation_offsets=lg.d,
            initial_state_mean=m1, initial_state_covariance=P1)
        t_pk, *_ = measure(lambda: kf.smooth(y1), repeat)
        best = min(t_sym, t_sx, t_sxc)
        out.append(Figure("estep.pykalman", "smoother, pykalman (N = 1)", t_pk, repeat, 1,
                          f"{t_pk / best:.0f}× the symbolic, {t_pk / t_np:.0f}× the NumPy smoother"))
    t_e, *_ = measure(lambda: _numpy_estep(prob), repeat)
    out.append(Figure("estep.em", "EM's E-step: smoother + moments (N = 10)", t_e, repeat, 1))
    return out


# -- M-step --------------------------------------------------------------------------------------
def mstep_figures(repeat: int, scipy_budget: float, tol: float = 1e-6, K: int = 30) -> list[Figure]:
    """The paper's full M-step (F, e and Σ) by IPOPT and by SciPy CG with finite differences, same tolerance."""
    prob = em_problem(K, 10, settings=EMSettings.paper())
    pm = prob.problem.model
    ctl = prob.controller
    mom = _numpy_estep(prob)
    solver = mstep_solver(K, pm.nx, pm.nu, pm.ny, tol=tol)
    params = solver.params(pm, mom)
    theta0 = ctl.to_theta()
    t_ip, _, _, (theta_ip, st) = measure(lambda: solver.solve(theta0, params, chol_floor=0.01), repeat, min_time=0.0)
    nx, nu = pm.nx, pm.nu

    def neg_aux(th):
        try:
            c = LinearGaussianController.from_theta(th, K, nx, nu)
        except ValueError:  # a non-positive Cholesky diagonal: outside the parameterisation
            return 1e30
        return -expected_loglik(pm, c, mom)

    aux_ip = -neg_aux(theta_ip)
    target = aux_ip - tol * abs(aux_ip)
    state = {"nit": 0, "best": -np.inf}

    class Reached(Exception):
        pass

    t0 = time.perf_counter()

    def callback(xk):
        state["nit"] += 1
        state["best"] = max(state["best"], -neg_aux(xk))
        if state["best"] >= target or time.perf_counter() - t0 > scipy_budget:
            raise Reached

    try:
        scipy.optimize.minimize(neg_aux, theta0, method="CG", callback=callback, options={"gtol": tol, "maxiter": 10**6})
    except Reached:
        pass
    t_sp = time.perf_counter() - t0
    reached = state["best"] >= target
    if reached:
        note = "reached IPOPT's objective"
    elif t_sp > scipy_budget:
        note = f"stopped at the {scipy_budget:g} s budget short of IPOPT's objective: the ratio is a lower bound"
    else:
        note = f"CG stopped by itself {aux_ip - state['best']:.2g} short of IPOPT's objective"
    return [Figure("mstep.ipopt", "M-step, IPOPT, exact Hessian", t_ip, repeat, 1,
                   f"{st['iterations']} iterations, {st['status']}"),
            Figure("mstep.scipy_fd", "M-step, SciPy CG, finite differences", t_sp, 1, 1,
                   f"{state['nit']} iterations, {note}; {t_sp / t_ip:.0f}× IPOPT")]


# -- EM ------------------------------------------------------------------------------------------
def em_figures(repeat: int, K: int = 30, N: int = 10) -> list[Figure]:
    """EM on the model fitted to N rollouts; in the default quadratic mode EM observes one
    pseudo-observation sequence of the cost, so N enters only through the fit."""
    out = []
    prob = em_problem(K, N)
    pm, Y = prob.problem.model, prob.problem.y
    m1, P1 = prob.model.x1_mean, prob.model.x1_cov
    index = np.setdiff1d(np.arange(prob.controller.to_theta().size), theta_step_layout(pm.nx, pm.nu).sigma_index(K))
    fh = FilterHessian(K, pm.nx, pm.nu, pm.ny, compile="now")
    t_fh, *_ = measure(lambda: fh(prob.controller, pm, Y, m1, P1, index=index), repeat)
    # the same adjoint with its per-step kernels in casadi's virtual machine (not compiled)
    fh_vm = FilterHessian(K, pm.nx, pm.nu, pm.ny, compile="never")
    t_vm, *_ = measure(lambda: fh_vm(prob.controller, pm, Y, m1, P1, index=index), repeat)
    # what a Newton step does with its Hessian besides computing it: the Jacobi-scaled eigensystem
    _, g, H = fh(prob.controller, pm, Y, m1, P1, index=index)
    t_eig, *_ = measure(lambda: scaled_newton_system(g, H, None), repeat)
    si = SymbolicInference(K, pm.nx, pm.nu, pm.ny, N=Y.shape[0])
    args = si.inputs(prob.controller, pm, Y, m1, P1)
    t_b, _ = once(lambda: si.loglik_hess_mean)
    t_ad, *_ = measure(lambda: si.loglik_hess_mean(*args), max(3, repeat // 2), min_time=0.0)
    how = "compiled kernels" if fh.kernels_compiled else "kernels interpreted (no compiler)"
    out += [Figure("em.newton_hessian", f"Newton Hessian [{index.size}²], second-order adjoint, {how}", t_fh,
                   repeat, 1, f"{t_vm / t_fh:.1f}× the interpreted kernels, {t_ad / t_fh:.0f}× faster than casadi's"),
            Figure("em.newton_hessian_interpreted", "Newton Hessian, second-order adjoint, kernels interpreted", t_vm,
                   repeat, 1),
            Figure("em.newton_hessian_casadi", "Newton Hessian, casadi forward-over-reverse", t_ad, max(3, repeat // 2),
                   1, f"graph built in {t_b:.2f} s"),
            Figure("em.newton_system", f"Newton step's scaled eigensystem [{index.size}²]", t_eig, repeat, 1,
                   f"once per Newton step, beside its Hessian ({t_eig / t_fh:.1f}× it)")]
    # the same step in O(K): the stage-wise model, its diagonal blocks (the Jacobi scale) and one Riccati pass
    local = index[index < fh.p]
    t_sm, _, _, sm = measure(lambda: fh.stage_model(prob.controller, pm, Y, m1, P1, local=local), repeat)
    D2 = np.abs(np.diagonal(diagonal_blocks(sm), axis1=1, axis2=2))
    t_ric, *_ = measure(lambda: riccati_step(sm, D2), repeat)
    out += [Figure("em.stage_model", f"Newton step, stage-wise model (K = {K}), {how}", t_sm, repeat, 1,
                   f"{t_fh / t_sm:.1f}× faster than the dense Hessian"),
            Figure("em.riccati_step", "Newton step, stage-wise: one Riccati pass", t_ric, repeat, 1,
                   f"once per try; dense Hessian + eigensystem / stage-wise model + one pass: "
                   f"{(t_fh + t_eig) / (t_sm + t_ric):.1f}×")]
    # the likelihood alone, as the Newton step's candidates need it: one compiled pass against NumPy's filter
    t_ll, *_ = measure(lambda: fh.loglik(prob.controller, pm, Y, m1, P1), repeat)
    t_np, *_ = measure(lambda: kalman_filter(closed_loop(pm, prob.controller), Y, m1, P1), repeat)
    how = "compiled kernels" if fh.kernels_compiled else "kernels interpreted (no compiler)"
    out += [Figure("em.loglik_compiled", f"L_θ(Y), one pass of the filter's {how}", t_ll, repeat, 1,
                   f"{t_np / t_ll:.1f}× NumPy's filter"),
            Figure("em.loglik_numpy", "L_θ(Y), NumPy's filter (closed loop built and checked)", t_np, repeat, 1)]
    for rule, settings in (("newton", EMSettings()), ("newton_stagewise", EMSettings(newton_solver="stagewise")),
                           ("paper", EMSettings.paper())):
        p = em_problem(K, N, settings=settings)
        p.optimizer.iterate(p.problem, p.controller, m1, P1, p.model)  # builds the graphs once
        parts = {"estep": [], "mstep": [], "covariance": []}
        totals = []
        for _ in range(repeat):
            t0 = time.perf_counter()
            _, rec = p.optimizer.iterate(p.problem, p.controller, m1, P1, p.model)
            totals.append(time.perf_counter() - t0)
            for key in parts:
                parts[key].append(rec.seconds[key])
        med = {k: float(np.median(v)) for k, v in parts.items()}
        detail = ", ".join(f"{k} {v * 1e3:.1f} ms" for k, v in med.items())
        if rule == "paper":
            out.append(Figure("em.covariance_update", "covariance update (information matrix)", med["covariance"],
                              repeat, 1))
        label = ("one EM iteration, step rule 'newton', stage-wise solver" if rule == "newton_stagewise"
                 else f"one EM iteration, step rule {rule!r}")
        out.append(Figure(f"em.iteration_{rule}", label, float(np.median(totals)), repeat, 1,
                          detail + (f", {rec.newton['hessians']} models, {rec.newton['tries']} tries" if rec.newton else "")))
    return out


# -- pipeline ------------------------------------------------------------------------------------
def identification_figures(prob, repeat: int) -> list[Figure]:
    """The identification's Hessian and solve, the second-order adjoint beside casadi's own, one problem."""
    traj = prob.trajectories
    N, K, nu = traj.actions.shape
    nx = traj.observations.shape[2]
    R = prob.dynamics.measurement_covariance(nx)
    init = naive_fit(traj.observations, traj.actions, R, with_loglik=False)
    noise = tuple(float(v) for v in np.diag(R))
    Xm, U = pack_identification_data(traj.observations, traj.actions)
    p = np.concatenate([Xm.reshape(-1, order="F"), U.reshape(-1, order="F"), [0.0, 0.0]])
    lbx = theta_lower_bounds(nx, nu, 1e-6)
    x0 = np.maximum(pack_theta(init.A, init.B, init.c, init.Q, init.x1_mean, init.x1_cov), lbx + 1e-6)
    out, per = [], {}
    for how, label in (("adjoint", "second-order adjoint"), ("casadi", "casadi forward-over-reverse")):
        solver = identification_solver.__wrapped__(nx, nu, K, N, noise, 500, 1e-8, how)
        hess = solver.get_function("nlp_hess_l")
        per[how], *_ = measure(lambda: hess(x0, p, 1.0, ca.DM(0, 1)), repeat, min_time=0.0)
        t_solve, _, _, sol = measure(lambda: solver(x0=x0, p=p, lbx=lbx), 1, min_time=0.0)
        stats = solver.stats()
        detail = (f"{stats['iter_count']} IPOPT iterations, {stats['return_status']}, "
                  f"objective {float(sol['f']):.12g}")
        out.append(Figure(f"pipeline.identification_hessian_{how}", f"identification Hessian (K={K}, N={N}), {label}",
                          per[how], repeat, 1, "" if how == "adjoint" else f"{per[how] / per['adjoint']:.1f}x the adjoint's"))
        out.append(Figure(f"pipeline.identification_solve_{how}", f"identification solve (K={K}, N={N}), {label}",
                          t_solve, 1, 1, detail))
    return out


def pipeline_figures(repeat: int, study: bool, K: int = 30) -> list[Figure]:
    out = []
    prob = em_problem(K, 20)
    out += identification_figures(prob, repeat)
    t_fit, *_ = measure(lambda: DynamicsFitter(prob.dynamics).fit(prob.trajectories), max(3, repeat // 2),
                        min_time=0.0)
    out.append(Figure("pipeline.fit", "dynamics fit (noise-aware, GMM prior, M = 20)", t_fit, max(3, repeat // 2), 1))
    n = 50
    t_roll, *_ = measure(lambda: sample_rollouts(prob.env, prob.controller, [0], n, seed=1), 3, min_time=0.0)
    # the same rollouts one episode at a time through gymnasium's reset/step (a replaced reset_batch
    # on the instance turns the lockstep path off, as for any environment without one)
    single = system_of(prob.task).make_env().unwrapped
    single.reset_batch = None
    t_one, *_ = measure(lambda: sample_rollouts(single, prob.controller, [0], n, seed=1), 3, min_time=0.0)
    out += [Figure("pipeline.env_steps", "environment steps per second, rollouts in lockstep", n * K / t_roll, 3, 1,
                   f"{n} rollouts of {K} steps in {t_roll:.2f} s (a rate, not seconds); {t_one / t_roll:.1f}× one "
                   "episode at a time"),
            Figure("pipeline.env_steps_one_by_one", "environment steps per second, one episode at a time",
                   n * K / t_one, 3, 1, "gymnasium's reset/step (a rate, not seconds)")]
    # one GPS iteration's pairs: 2 conditions × 10 rollouts, labelled by their controllers
    trajs = [sample_rollouts(prob.env, prob.controller, [c], 10, seed=2 + c) for c in (0, 1)]
    targets = targets_from_controllers(Trajectories.concatenate(trajs), [prob.controller, prob.controller])
    t_pol, *_ = measure(lambda: PolicyLearner(K, PolicySettings(num_threads=1)).fit(*targets), 3, min_time=0.0)
    out.append(Figure("pipeline.policy", "policy training, one GPS iteration (600 pairs)", t_pol, 3, 1))
    if study:
        with tempfile.TemporaryDirectory() as tmp:
            cmd = [sys.executable, "-m", "emgps_casadi.cli", "reproduce", "--quick", "--out", str(Path(tmp) / "study")]
            t_study, res = once(lambda: subprocess.run(cmd, capture_output=True, text=True))
        ok = res.returncode == 0
        out.append(Figure("pipeline.reproduce_quick", "emgps reproduce --quick (wall)", t_study if ok else float("nan"),
                          1, 1, "" if ok else f"failed: {res.stderr.strip().splitlines()[-1:]}"))
    return out


# -- scaling -------------------------------------------------------------------------------------
def scaling_rows(horizons, rollouts, repeat: int) -> list[dict]:
    """Return per (K, N) the seconds of the E-step, the M-step, a fresh fit and one Newton Hessian."""
    rows = []
    grid = [(K, rollouts[0]) for K in horizons] + [(horizons[0], N) for N in rollouts[1:]]
    for K, N in grid:
        prob = em_problem(K, N)
        pm, Y = prob.problem.model, prob.problem.y
        m1, P1 = prob.model.x1_mean, prob.model.x1_cov
        t_e, _, _, mom = measure(lambda: _numpy_estep(prob), repeat, min_time=0.0)
        solver = mstep_solver(K, pm.nx, pm.nu, pm.ny, tol=EMSettings().newton_fallback_tol)
        params = solver.params(pm, mom)
        theta0 = prob.controller.to_theta()
        t_m, *_ = measure(lambda: solver.solve(theta0, params, chol_floor=0.01, fix_covariance=True), repeat,
                          min_time=0.0)
        fit = DynamicsFitter(prob.dynamics)
        fit.fit(prob.trajectories)  # the identification NLP of this N, built once
        t_f, *_ = measure(lambda: DynamicsFitter(prob.dynamics).fit(prob.trajectories), 1, min_time=0.0, warmup=False)
        index = np.setdiff1d(np.arange(theta0.size), solver.sigma_index)
        fh = FilterHessian(K, pm.nx, pm.nu, pm.ny, compile="now")
        t_h, *_ = measure(lambda: fh(prob.controller, pm, Y, m1, P1, index=index), 1, min_time=0.0)
        local = index[index < fh.p]

        def stagewise():  # what one stage-wise Newton step needs: the model, its scale, one Riccati pass
            sm = fh.stage_model(prob.controller, pm, Y, m1, P1, local=local)
            return riccati_step(sm, np.abs(np.diagonal(diagonal_blocks(sm), axis1=1, axis2=2)))
        t_s, *_ = measure(stagewise, max(1, repeat // 2), min_time=0.0)
        rows.append({"K": K, "N": N, "estep": t_e, "mstep": t_m, "fit": t_f, "newton_hessian": t_h,
                     "newton_stagewise": t_s})
    return rows


def run_bench(quick: bool = False, study: bool = True, progress=None) -> dict:
    """Run every section and return the results as JSON data (see the module docstring).

    ``quick``: fewer repetitions, a smaller scaling grid, a shorter SciPy budget and no study run.
    """
    repeat = 3 if quick else 7
    say = progress or (lambda msg: None)
    t0 = time.perf_counter()
    sections = {}
    for name, fn in (("build", lambda: build_figures()),
                     ("estep", lambda: estep_figures(repeat)),
                     ("mstep", lambda: mstep_figures(repeat, 20.0 if quick else 120.0)),
                     ("em", lambda: em_figures(repeat)),
                     ("pipeline", lambda: pipeline_figures(repeat, study and not quick))):
        say(f"{name} …")
        sections[name] = [f._asdict() for f in fn()]
    say("scaling …")
    scaling = scaling_rows(QUICK_K if quick else SCALING_K, QUICK_N if quick else SCALING_N, repeat)
    return {"quick": quick, "machine": machine(), "sections": sections, "scaling": scaling,
            "seconds": time.perf_counter() - t0, "git_revision": git_revision(),
            "date": datetime.date.today().isoformat()}
