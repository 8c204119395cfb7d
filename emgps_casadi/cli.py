"""The ``emgps`` command line: ``emgps rollout``, ``emgps em``, ``emgps run`` and ``emgps evaluate``."""

from __future__ import annotations

import argparse
import dataclasses
import os
import re
import sys
from pathlib import Path

import numpy as np

from . import __version__
from .errors import UsageError
from .field_docs import field_default, field_docs, field_help, first_sentence
from .files import write_json
from .tasks import INITIAL_CONTROLLERS


EM_FLAGS = {
    "iterations": "--iterations", "rollouts_per_condition": "--rollouts", "evaluation_rollouts": "--eval-rollouts",
    "temperature": "--temperature", "inner_iterations": "--inner-iterations", "newton_steps": "--newton-steps",
    "step_rule": "--step-rule", "mode": "--mode", "covariance_update": "--covariance-update", "latent": "--latent",
    "noise_aware": "--noise-aware", "seed": "--seed", "method": "--dynamics", "conditions": "--condition",
    "initial_controllers": "--start, --variance", "task": "TASK",
}
"""The ``emgps em`` flag of each setting, so that a setting's message names what the user typed."""

GPS_FLAGS = {
    "rollouts_per_condition": "--rollouts", "evaluation_rollouts": "--eval-rollouts", "initial_variance": "--variance",
    "identification": "--identification", "initialisation": "--init", "seed": "--seed",
}
"""The same for the settings of ``emgps run``."""


def _is_user_error(err: BaseException) -> bool:
    """Whether ``err`` is input the user can fix: printed in one line rather than with a traceback.

    Every validation in the package raises :class:`~emgps_casadi.errors.UsageError`; any other
    ``ValueError`` (NumPy's ``LinAlgError``, a broadcast error) is a bug or a numerical failure.
    """
    return isinstance(err, UsageError)


def _flagged(err: BaseException, flags: dict) -> UsageError:
    """Return ``err`` as a UsageError that names the flag the user typed.

    A leading ``setting:`` becomes the flag; a resumed run's ``a different settings.temperature``
    gets the flag beside it.
    """
    message = str(err)
    name, sep, rest = message.partition(":")
    if sep and name in flags:
        return UsageError(f"{flags[name]}:{rest}")
    match = re.search(r"a different ([\w.]+);", message)
    if match:
        key = match.group(1)
        section, _, field = key.partition(".")
        flag = flags.get(key) or (flags.get(field) if section in ("settings", "dynamics") else flags.get(section))
        if flag:
            message = message.replace(f"a different {key};", f"a different {key} ({flag});", 1)
    return UsageError(message)


def _check_at_least(flag: str, value, low: int) -> None:
    if value is not None and value < low:
        raise UsageError(f"{flag}: must be at least {low}, got {value}")


def _check_positive(flag: str, value) -> None:
    if value is not None and not (np.isfinite(value) and value > 0):
        raise UsageError(f"{flag}: must be a positive number, got {value}")


def _check_condition(task, condition) -> None:
    n = len(task.conditions)
    if condition is not None and not 0 <= condition < n:
        raise UsageError(f"--condition: the task has {n} conditions (0 to {n - 1}), got {condition}")


def _output_folder(out: Path) -> Path:
    """Return ``out`` (``--out``), created and checked writable before any work is done."""
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out: {out} exists and is not a folder")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise UsageError(f"--out: cannot create the folder {out} ({err.strerror or err})") from None
    if not os.access(out, os.W_OK | os.X_OK):
        raise UsageError(f"--out: the folder {out} is not writable")
    return out


def cmd_rollout(args) -> int:
    from .config import load_task
    from .evaluation.plots import plot_trajectories
    from .rollouts import Trajectories, sample_rollouts
    from .tasks import system_of

    task = load_task(args.task)
    system = system_of(task)
    env = system.make_env()
    _check_condition(task, args.condition)
    conditions = range(len(task.conditions)) if args.condition is None else [args.condition]
    # each condition's own controller (aimed at its target where the targets differ)
    seeds = np.random.SeedSequence(args.seed).generate_state(len(conditions))
    traj = Trajectories.concatenate([
        sample_rollouts(env, system.initial_controller(args.controller, args.variance, c), [c], args.n, seed=int(s))
        for c, s in zip(conditions, seeds)])
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    traj.save(out / "rollouts.npz")
    test = system.success_test()
    figure = ""
    if hasattr(test, "position_center"):
        # the paths in the plane of the test's position ellipse (the point mass's positions)
        fig = plot_trajectories(traj, test.position_center, title=f"{task.name}: {args.controller} controller",
                                radii=test.position_radii)
        fig.savefig(out / "trajectories.png", dpi=110)
        figure = ", trajectories.png"
    dist = test.distance(traj)  # at the tested state, as every other report
    summary = {
        "task": task.name,
        "controller": args.controller,
        "rollouts": int(traj.N),
        "seed": args.seed,
        "mean_cost_to_go": float(traj.cost_to_go().mean()),
        "median_final_distance": float(np.median(dist)),
    }
    write_json(out / "summary.json", summary)
    print(
        f"{traj.N} rollouts of the {args.controller} controller on {task.name}: mean cost-to-go "
        f"{summary['mean_cost_to_go']:.1f}, median final distance {summary['median_final_distance']:.2f}"
    )
    print(f"results in {out}/ (rollouts.npz{figure}, summary.json)")
    return 0


def cmd_em(args) -> int:
    from .config import load_task
    from .dynamics import DynamicsSettings
    from .em import EMSettings, EMTrajectoryOptimizer
    from .evaluation.plots import plot_em_history
    from .tasks import system_of

    task = load_task(args.task)
    if args.iterations is None:
        args.iterations = task.iterations
    # every flag is checked before any work, each message naming the flag
    _check_at_least("--iterations", args.iterations, 1)
    _check_at_least("--rollouts", args.rollouts, 1)
    _check_at_least("--eval-rollouts", args.eval_rollouts, 2)  # the true cost's standard error needs two
    system = system_of(task)
    if args.variance is None:
        args.variance = system.initial_variance
    _check_positive("--variance", args.variance)
    _check_positive("--temperature", args.temperature)
    _check_at_least("--seed", args.seed, 0)
    n_conditions = len(task.conditions)
    _check_condition(task, args.condition)
    preset = EMSettings.paper if args.step_rule == "paper" else EMSettings
    chosen = {k: v for k, v in dict(
        mode=args.mode, covariance_update=args.covariance_update, temperature=args.temperature,
        noise_aware=args.noise_aware, latent=args.latent, inner_iterations=args.inner_iterations,
        newton_steps=args.newton_steps, rollouts_per_condition=args.rollouts,
        evaluation_rollouts=args.eval_rollouts, seed=args.seed,
    ).items() if v is not None}
    try:
        # the task's system's defaults first (EMSettings.for_task), then what the flags chose
        settings = preset(**{**system.em_defaults, **chosen})
    except UsageError as err:
        raise _flagged(err, EM_FLAGS) from None
    out = _output_folder(Path(args.out))
    env = system.make_env()
    conditions = None if args.condition is None else [args.condition]
    chosen_conditions = range(n_conditions) if conditions is None else conditions
    controller0 = [system.initial_controller(args.start, args.variance, c) for c in chosen_conditions]
    dynamics = DynamicsSettings.for_task(task, **({} if args.dynamics is None else {"method": args.dynamics}))
    opt = EMTrajectoryOptimizer(system.cost(chosen_conditions[0]), settings, cost_channel=dynamics.cost_channel)
    try:
        _, records = opt.run(env, controller0, args.iterations, dynamics_settings=dynamics,
                             conditions=conditions, out_dir=out, progress=not args.quiet)
    except UsageError as err:
        raise _flagged(err, EM_FLAGS) from None
    fig = plot_em_history(records, title=f"{task.name}: EM, {settings.step_rule} step, mode {settings.mode}")
    fig.savefig(out / "em_history.png", dpi=110)
    first = np.mean([r.true_cost for r in records if r.iteration == 0])
    last = [r for r in records if r.iteration == args.iterations]
    print(f"true cost-to-go {first:.4g} -> {np.mean([r.true_cost for r in last]):.4g} after {args.iterations} EM "
          f"iterations ({settings.step_rule} step, {settings.mode} mode); success "
          + ", ".join(f"condition {r.condition}: {r.success_rate:.0%}"
                      + ("" if r.success_probability is None else f" (exact {r.success_probability:.1%})")
                      for r in last))
    for r in last:
        if r.reference:
            print(f"  condition {r.condition}: {system.reference_names['oracle']} {r.reference['oracle']:.4g}, "
                  f"{system.reference_names['lqr']} {r.reference['lqr']:.4g} (expected costs)")
    print(f"results in {out}/ (history.json, controllers.npz, rollouts_*.npz, em_history.png)")
    return 0


def _gps_settings(args, algorithm: str):
    from .gps import GPSSettings

    chosen = {k: v for k, v in dict(
        identification=args.identification, rollouts_per_condition=args.rollouts,
        evaluation_rollouts=args.eval_rollouts, initialisation=args.init, initial_variance=args.variance,
        seed=args.seed,
    ).items() if v is not None}
    try:
        return GPSSettings(algorithm=algorithm, **chosen)
    except ValueError as err:
        if not _is_user_error(err):
            raise
        raise _flagged(err, GPS_FLAGS) from None


def _baseline_controllers(source: Path, baseline: str, conditions):
    """Return the final local controllers of the baseline run in ``source`` (``--from``), checked."""
    from .controllers import load_controllers
    from .learning_loop.run_folder import finished_run

    hist = finished_run(source, "--from", needs=("controllers.npz",), algorithm=baseline, what="baseline run")
    saved = hist["conditions"]
    wanted = saved if conditions is None else conditions
    missing = sorted(set(wanted) - set(saved))
    if missing:
        raise UsageError(f"--condition: the run in {source} has no condition {missing[0]}")
    ctls = load_controllers(source / "controllers.npz")
    return [ctls[saved.index(c)] for c in wanted], wanted


def cmd_run(args) -> int:
    from .config import load_task
    from .em import EMSettings
    from .tasks import system_of
    from .evaluation.learning_curves import emgps_rows, plot_gps_history
    from .gps import EMGPS_ALGORITHMS, EMGPSSettings, run_emgps, run_gps

    task = load_task(args.task)
    if args.iterations is not None and args.iterations < 1:
        raise UsageError(f"--iterations: must be at least 1, got {args.iterations}")
    # the settings' own checks name their fields (rollouts_per_condition); these name the flags
    _check_at_least("--rollouts", args.rollouts, 2)
    _check_at_least("--eval-rollouts", args.eval_rollouts, 2)
    _check_positive("--variance", args.variance)
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out: {out} exists and is not a folder")
    conditions = None if args.condition is None else [args.condition]
    env = system_of(task).make_env()
    if args.algorithm not in EMGPS_ALGORITHMS:
        if args.from_dir is not None:
            raise UsageError("--from: only the EM-GPS variants (emgps-*) start from a saved baseline")
        settings = _gps_settings(args, args.algorithm)
        res = run_gps(env, settings, iterations=args.iterations, conditions=conditions, out_dir=out,
                      progress=not args.quiet)
        rows, label = res.records, f"{settings.algorithm} ({settings.identification} fit)"
    else:
        baseline = EMGPS_ALGORITHMS[args.algorithm]
        if args.from_dir is None:
            base = run_gps(env, _gps_settings(args, baseline), iterations=args.iterations, conditions=conditions,
                           out_dir=out / "baseline", progress=not args.quiet)
            controllers0 = base.controllers
        else:
            controllers0, conditions = _baseline_controllers(Path(args.from_dir), baseline, conditions)
        sizes = {k: v for k, v in dict(rollouts_per_condition=args.rollouts,
                                       evaluation_rollouts=args.eval_rollouts).items() if v is not None}
        em = (EMSettings.paper if args.step_rule == "paper" else EMSettings)(**sizes)
        policy = dataclasses.replace(EMGPSSettings().policy, step_input=args.step_input)
        settings = EMGPSSettings(em=em, policy=policy, **{k: v for k, v in dict(
            seed=args.seed, evaluation_rollouts=args.eval_rollouts).items() if v is not None})
        res = run_emgps(env, controllers0, settings, iterations=args.em_iterations or args.iterations,
                        conditions=conditions, out_dir=out, progress=not args.quiet)
        rows = emgps_rows(res.em_records, res.policy_records)
        label = f"{args.algorithm} (EM {em.step_rule} step from {baseline})"
    fig = plot_gps_history(rows, title=f"{task.name}: {label}")
    fig.savefig(out / "learning_curve.png", dpi=110)
    rows = [r if isinstance(r, dict) else r.__dict__ for r in rows]
    last_it = max(r["iteration"] for r in rows)
    for r in (r for r in rows if r["iteration"] == last_it and r["policy"]):
        ref = r["reference"]
        names = system_of(task).reference_names
        ref_s = f" ({names['oracle']} {ref['oracle']:.4g}, {names['lqr']} {ref['lqr']:.4g})" if ref else ""
        print(f"condition {r['condition']} after {last_it} iterations: local controller "
              f"{r['controller']['true_cost']:.4g}, global policy {r['policy']['true_cost']:.4g}{ref_s}; policy "
              f"success {r['policy']['success_rate']:.0%}, final distance {r['policy']['final_distance']:.2f}")
    print(f"results in {out}/ (history.json, controllers.npz, policy.pt, learning_curve.png)")
    return 0


def cmd_evaluate(args) -> int:
    from .config import task_from_dict
    from .evaluation import evaluate_policy, make_test_set, reference_evaluations
    from .learning_loop.run_folder import finished_run
    from .policy import GaussianMLPPolicy, for_condition
    from .tasks import system_of

    run = Path(args.run_dir)
    hist = finished_run(run, "RUN_DIR", needs=("policy.pt",), what="run with a policy")
    for flag, value, low in (("--n-dists", args.n_dists, 1), ("--n-rollouts", args.n_rollouts, 2)):
        if value < low:
            raise UsageError(f"{flag}: must be at least {low}, got {value}")
    if args.test_spread < 0:
        raise UsageError(f"--test-spread: must be non-negative, got {args.test_spread}")
    if args.noise is not None and args.noise < 0:
        raise UsageError(f"--noise: must be a non-negative variance, got {args.noise}")
    task = task_from_dict(hist["task"])
    if args.noise is not None:
        task = task.replace(noise__variance=args.noise)
    policy = GaussianMLPPolicy.load(run / "policy.pt")
    test_set = make_test_set(task, args.n_dists, args.test_spread, args.test_seed)
    seen = system_of(test_set.task(task))  # the policy sees each test target where the task has targets
    ev = evaluate_policy(task, [for_condition(policy, seen.target(j)) for j in range(test_set.n_dists)], test_set,
                         args.n_rollouts, seed=args.test_seed)
    refs = reference_evaluations(task, test_set, args.n_rollouts, seed=args.test_seed)
    result = {"run": str(run), "algorithm": hist.get("algorithm"), "noise_variance": task.noise.variance,
              "test_set": test_set.to_dict(), "n_rollouts": args.n_rollouts, "policy": ev.summary(),
              "reference": {name: r.summary() for name, r in refs.items()}}
    out = Path(args.out) if args.out else run / "evaluation.json"
    write_json(out, result)
    names = seen.reference_names
    for name, summ in (("global policy", result["policy"]), (names["oracle"], result["reference"]["oracle"]),
                       (names["lqr"], result["reference"]["lqr"])):
        print(f"{name:>20}: success {summ['success']}/{summ['n_experiments']}, cost median {summ['cost_median']:.4g} "
              f"[{summ['cost_q1']:.4g}, {summ['cost_q3']:.4g}], final distance {summ['final_distance_mean']:.3g}")
    print(f"written to {out}")
    return 0


def cmd_reproduce(args) -> int:
    from .study import StudyConfig, reproduce

    if args.seeds is not None and args.seeds < 1:
        raise UsageError(f"--seeds: must be at least 1, got {args.seeds}")
    if args.jobs is not None and args.jobs < 1:
        raise UsageError(f"--jobs: must be at least 1, got {args.jobs}")
    from .config import load_task
    from .study.reproduce import DEFAULT_TASK

    task = load_task(DEFAULT_TASK if args.task is None else args.task)
    config = StudyConfig.for_task(task, quick=args.quick)
    if args.seeds is not None:
        config = config.replace(seeds=tuple(range(args.seeds)))
    name = "reproduce" if args.task is None else f"reproduce-{task.name}"
    out = Path(args.out if args.out else (f"results/{name}-quick" if args.quick else f"results/{name}"))
    mode = "quick" if args.quick else "full"
    print(f"EM-GPS reproduction study ({task.name}, {mode}): {len(config.variants)} variants × {len(config.seeds)} "
          f"seeds into {out}/", flush=True)
    summary = reproduce(out, config, task, jobs=args.jobs, progress=not args.quiet)
    rows = summary["variants"]
    for name, r in rows.items():
        if r.get("failed"):
            print(f"{name:>26}: failed (see {out}/runs/)")
            continue
        print(f"{name:>26}: success {r['success']['mean']:.1f}/{r['success']['n_experiments']}, cost median "
              f"{r['cost_median']:.4g}, final distance {r['final_distance_mean']:.3g}")
    print(f"report in {out}/report.md (summary.json, figures) after {summary['seconds']['total'] / 60:.1f} min")
    return 1 if summary["failed_cells"] else 0


def cmd_study(args) -> int:
    from .study.reproduce import default_jobs
    from .study.sweep import load_sweep, run_sweep

    if args.jobs is not None and args.jobs < 1:
        raise UsageError(f"--jobs: must be at least 1, got {args.jobs}")
    if args.address and args.executor != "dask":
        raise UsageError("--address: only with --executor dask")
    sweep = load_sweep(args.sweep)
    out = Path(args.out) if args.out else Path("results") / Path(args.sweep).stem
    jobs = args.jobs or default_jobs()
    n = len(sweep.points()) * len(sweep.config.variants) * len(sweep.config.seeds)
    where = args.address or ("a local Dask cluster" if args.executor == "dask" else "a local process pool")
    print(f"sweep {args.sweep}: {len(sweep.points())} grid points, {n} cells on {where} into {out}/", flush=True)
    summary = run_sweep(sweep, out, args.executor, jobs, args.address,
                        progress=None if args.quiet else (lambda m: print(f"  {m}", flush=True)))
    print((out / "sweep.md").read_text())
    if summary["failed"]:
        print(f"{len(summary['failed'])} cells failed (after a retry): see {out}/sweep.json")
    return 1 if summary["failed"] else 0


def cmd_bench(args) -> int:
    from .bench import markdown, run_bench, write_results

    out = Path(args.out)
    if out.exists() and not out.is_file():
        raise UsageError(f"--out: {out} exists and is not a file")
    if out.suffix != ".json":
        raise UsageError(f"--out: {out} must name a .json file (the table goes beside it as .md)")
    print(f"emgps bench{' --quick' if args.quick else ''}: measuring (each figure side by side, one process) …",
          flush=True)
    results = run_bench(quick=args.quick, study=not args.no_study, progress=lambda m: print(f"  {m}", flush=True))
    paths = write_results(results, out)
    print(markdown(results))
    print("written: " + ", ".join(str(p) for p in paths.values()))
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="emgps", description="EM-based Guided Policy Search on noisily measured systems (emgps-casadi)."
    )
    parser.add_argument("--version", action="version", version=f"emgps-casadi {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser(
        "rollout",
        help="sample rollouts of a simple controller and plot them",
        description="Sample rollouts of a zero or exact-model LQR controller on a task and write "
        "DIR/rollouts.npz, DIR/trajectories.png and DIR/summary.json.",
    )
    p.add_argument("task", help="task file, e.g. models/pointmass.toml")
    p.add_argument(
        "--controller",
        choices=INITIAL_CONTROLLERS,
        default="lqr",
        help="zero: zero-mean actions; lqr: finite-horizon LQR on the exact linear point mass (default)",
    )
    p.add_argument("--n", type=int, default=10, help="rollouts per condition (default 10)")
    p.add_argument("--condition", type=int, default=None, help="only this condition (default: all)")
    p.add_argument("--variance", type=float, default=0.01, help="exploration variance of the controller (default 0.01)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--out", default="results/rollout", help="output folder (default results/rollout)")
    p.set_defaults(func=cmd_rollout)

    from .dynamics.settings import METHODS, DynamicsSettings
    from .em.settings import COVARIANCE_UPDATES, LATENTS, OBSERVATION_MODES, STEP_RULES, EMSettings

    p = sub.add_parser(
        "em",
        help="run the EM loop (sample, refit, EM, evaluate) on a task",
        description="Run EM trajectory optimisation on the true, noisily measured system: every "
        "iteration samples rollouts, refits the dynamics with the true states latent, takes an EM "
        "step and measures the controller on fresh rollouts. Writes DIR/history.json, "
        "DIR/controllers.npz, the rollouts and DIR/em_history.png; an interrupted run resumes.",
    )
    p.add_argument("task", help="task file, e.g. models/pointmass.toml")
    newton, paper = EMSettings(), EMSettings.paper()

    def em_help(name, text=None):
        # the field's own docstring, or ``text``, and its default under each step rule
        a, b = getattr(newton, name), getattr(paper, name)
        default = f"{a}" if a == b or name == "step_rule" else f"{a} with --step-rule newton, {b} with paper"
        return f"{text or first_sentence(field_docs(EMSettings).get(name, name))} (default: {default})"

    p.add_argument("--step-rule", choices=STEP_RULES, default=None,
                   help=em_help("step_rule", "newton: Newton-accelerated EM on the mean parameters, Σ shrunk; paper: "
                                "the full M-step and the information-matrix update, with the paper's temperature and "
                                "a noise-blind closed loop unless those flags say otherwise"))
    p.add_argument("--mode", choices=OBSERVATION_MODES, default=None, help=em_help("mode", "observation mode (SPEC §6)"))
    p.add_argument("--covariance-update", choices=COVARIANCE_UPDATES, default=None,
                   help=em_help("covariance_update", "covariance update"))
    p.add_argument("--temperature", type=float, default=None, help=em_help("temperature"))
    p.add_argument("--noise-aware", action=argparse.BooleanOptionalAction, default=None,
                   help=em_help("noise_aware", "plan with the measurement noise F ϖ Fᵀ of feedback on measured states"))
    p.add_argument("--latent", choices=LATENTS, default=None, help=em_help("latent", "auxiliary function of the M-step"))
    p.add_argument("--inner-iterations", type=int, default=None, help=em_help("inner_iterations"))
    p.add_argument("--newton-steps", type=int, default=None, help=em_help("newton_steps"))
    p.add_argument("--dynamics", choices=METHODS, default=None,
                   help=f"identification method (SPEC §2.5; default: {field_default(DynamicsSettings, 'method')})")
    p.add_argument("--start", choices=("drift", "lqr"), default="drift",
                   help="initial controller: drift (no feedback, reaches the target at the end) or exact-model lqr")
    p.add_argument("--variance", type=float, default=None,
                   help="initial controller covariance (default: the task's system's, System.initial_variance)")
    p.add_argument("--iterations", type=int, default=None, help="EM iterations (default: the task file's)")
    p.add_argument("--rollouts", type=int, default=None,
                   help=em_help("rollouts_per_condition", "rollouts per condition and iteration"))
    p.add_argument("--eval-rollouts", type=int, default=None,
                   help=em_help("evaluation_rollouts", "fresh rollouts per evaluation"))
    p.add_argument("--condition", type=int, default=None, help="only this condition (default: all)")
    p.add_argument("--seed", type=int, default=None, help=em_help("seed", "random seed"))
    p.add_argument("--out", default="results/em", help="output folder (default results/em)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_em)

    from .gps.emgps import EMGPS_ALGORITHMS
    from .gps.settings import ALGORITHM_DEFAULTS, ALGORITHMS, IDENTIFICATIONS, INITIALISATIONS, GPSSettings

    p = sub.add_parser(
        "run",
        help="run a GPS baseline (GPS:PI, GPS:iLQG, GPS:MD) on a task",
        description="Run a guided policy search baseline on the true, noisily measured system: every "
        "iteration samples rollouts, fits the dynamics (GPS-style on the measured states, or noise-aware), "
        "updates the local controllers (C-step) and trains the neural-network policy (S-step), and measures "
        "both on fresh rollouts. Writes DIR/history.json, DIR/controllers.npz (what EM starts from), "
        "DIR/policy.pt and DIR/learning_curve.png; an interrupted run resumes.",
    )
    p.add_argument("task", help="task file, e.g. models/pointmass.toml")
    p.add_argument("--algorithm", choices=ALGORITHMS + tuple(EMGPS_ALGORITHMS), required=True,
                   help="gps-pi: PI²-GPS; gps-ilqg: PILQR-GPS; gps-md: mirror-descent GPS; emgps-pi|ilqg|md: "
                        "EM-GPS from that baseline's local controllers (run first into DIR/baseline, or --from)")
    p.add_argument("--from", dest="from_dir", default=None,
                   help="EM-GPS only: start from the finished baseline run in this folder")
    p.add_argument("--em-iterations", type=int, default=None, help="EM-GPS only: EM iterations (default --iterations)")
    p.add_argument("--step-rule", choices=STEP_RULES, default=None,
                   help=f"EM-GPS only: EM's step rule (default: {EMSettings().step_rule}; paper: the paper's iteration)")
    p.add_argument("--step-input", action="store_true", help="EM-GPS only: the global policy also sees k/K")
    p.add_argument("--iterations", type=int, default=None, help="iterations (default: the task file's)")

    def by_algorithm(name):
        # GPSSettings leaves these None: the task's system's GPS default, else the algorithm's
        values = ", ".join(f"{a} {d[name]}" for a, d in ALGORITHM_DEFAULTS.items())
        return f"(default: the task's system's where it has one, else the algorithm's: {values})"

    p.add_argument("--identification", choices=IDENTIFICATIONS, default=None,
                   help="dynamics fit: gps (regression on the measured states) or noise-aware "
                        f"(default: {GPSSettings().identification})")
    p.add_argument("--rollouts", type=int, default=None,
                   help="rollouts per condition and iteration " + by_algorithm("rollouts_per_condition"))
    p.add_argument("--eval-rollouts", type=int, default=None,
                   help=f"fresh rollouts per evaluation (default: {GPSSettings().evaluation_rollouts})")
    p.add_argument("--init", choices=INITIALISATIONS, default=None,
                   help="initial local controller " + by_algorithm("initialisation"))
    p.add_argument("--variance", type=float, default=None,
                   help="initial controller covariance " + by_algorithm("initial_variance"))
    p.add_argument("--condition", type=int, default=None, help="only this condition (default: all)")
    p.add_argument("--seed", type=int, default=None, help=f"random seed (default: {GPSSettings().seed})")
    p.add_argument("--out", default="results/gps", help="output folder (default results/gps)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_run)

    p = sub.add_parser(
        "evaluate",
        help="evaluate a run's global policy on held-out initial-state distributions (SPEC §10)",
        description="Run the learned policy N(μ^L(x̃), Σ^L_k) of RUN_DIR on test initial-state distributions "
        "drawn around the training starts, on the true noisy system, beside the exact-model optimum and the "
        "noise-blind LQR on the same test set; writes the aggregates to JSON.",
    )
    p.add_argument("run_dir", help="a folder written by emgps run")
    from .study.config import StudyConfig

    for flag, name in (("--n-dists", "n_dists"), ("--n-rollouts", "n_rollouts"), ("--test-seed", "test_seed"),
                       ("--test-spread", "test_spread")):
        # the study's own test protocol (StudyConfig), so both evaluate on the same test set by default
        p.add_argument(flag, type=type(field_default(StudyConfig, name)), default=field_default(StudyConfig, name),
                       help=field_help(StudyConfig, name))
    p.add_argument("--noise", type=float, default=None, help="measurement-noise variance (default: the run's task)")
    p.add_argument("--out", default=None, help="output JSON (default RUN_DIR/evaluation.json)")
    p.set_defaults(func=cmd_evaluate)

    p = sub.add_parser(
        "reproduce",
        help="run the paper's study: three GPS baselines, EM-GPS from each, and the departures",
        description="Run every variant of the reproduction study (GPS:PI/iLQG/MD, EM-GPS from each, and the "
        "rows that measure this implementation's departures from the paper) on the same seeds, evaluate "
        "their policies on the same held-out test set beside the exact-model optimum and the noise-blind "
        "LQR, and write DIR/summary.json, DIR/report.md and the figures. Finished cells are kept on a re-run.",
    )
    p.add_argument("--quick", action="store_true",
                   help="a small demo study (StudyConfig.quick: 1 seed, GPS:MD and EM-GPS:MD from it, a small test "
                        "set; a task's system may have its own)")
    p.add_argument("--task", default=None, help="task file (default models/pointmass.toml; e.g. models/reacher.toml)")
    p.add_argument("--seeds", type=int, default=None, help="number of training seeds (default 3; quick: 1)")
    p.add_argument("--jobs", type=int, default=None, help="worker processes (default: the cores, at most 4)")
    p.add_argument("--out", default=None, help="output folder (default results/reproduce[-quick])")
    p.add_argument("--quiet", action="store_true", help="no line per finished cell")
    p.set_defaults(func=cmd_reproduce)

    p = sub.add_parser(
        "study",
        help="run a sweep of studies (task files × noise levels × horizons) on a process pool or a Dask cluster",
        description="Run the grid a sweep file names (see emgps_casadi.study.sweep): every grid point a study "
        "folder, every cell an independent job; finished cells are skipped on a re-run, a failed cell is "
        "retried once. Writes DIR/sweep.json and DIR/sweep.md.",
    )
    p.add_argument("sweep", help="sweep file (TOML)")
    p.add_argument("--executor", choices=("local", "dask"), default="local",
                   help="local: a process pool (default); dask: a Dask distributed cluster")
    p.add_argument("--address", default=None,
                   help="the Dask scheduler, e.g. tcp://HOST:8786 (default: a LocalCluster on loopback)")
    p.add_argument("--jobs", type=int, default=None, help="local workers (default: the cores, at most 4)")
    p.add_argument("--out", default=None, help="output folder (default results/<sweep file name>)")
    p.add_argument("--quiet", action="store_true", help="no line per finished job")
    p.set_defaults(func=cmd_study)

    p = sub.add_parser(
        "bench",
        help="time every stage of an EM-GPS iteration side by side (graph builds, E-step, M-step, fit, ...)",
        description="Measure, in one process so that the ratios hold on a noisy machine: the graph builds, "
        "the E-step (NumPy, symbolic, pykalman), the M-step (IPOPT against SciPy with finite differences), "
        "the covariance update, one EM iteration, a dynamics fit, environment steps, a policy training, "
        "emgps reproduce --quick, and how E-step, M-step and fit grow with the horizon and the rollouts. "
        "Writes FILE.json, FILE.md and FILE_scaling.png.",
    )
    p.add_argument("--quick", action="store_true",
                   help="fewer repetitions, a smaller scaling grid, a 20 s SciPy budget, no study run (about 2 min)")
    p.add_argument("--no-study", action="store_true", help="skip the emgps reproduce --quick run")
    p.add_argument("--out", default="results/bench.json", help="results file (default results/bench.json)")
    p.set_defaults(func=cmd_bench)
    return parser


def main(argv=None) -> int:
    """Run the ``emgps`` command line; return its exit status.

    Input the user can fix (:func:`_is_user_error`: a :class:`~emgps_casadi.config.UsageError`,
    or a setting's ``ValueError``) is one line ``emgps COMMAND: error: MESSAGE`` on stderr and
    status 2; a controller that diverged is one line and status 1. Everything else (a bug, a
    singular matrix, a solver failure) keeps its traceback.
    """
    parser = build_parser()
    args = parser.parse_args(argv)

    def error(message, status):
        print(f"emgps {args.command}: error: {' '.join(str(message).split())}", file=sys.stderr)
        return status

    try:
        return args.func(args)
    except FloatingPointError as err:
        # a run-time failure, not bad input: the controller produced a non-finite action
        return error(f"the controller diverged: {err}", 1)
    except ValueError as err:
        if not _is_user_error(err):
            raise
        return error(err, 2)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
