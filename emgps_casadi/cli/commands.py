"""The ``emgps`` commands: each takes its parsed flags, calls one library entry point and prints its lines.

A flag that sets a settings field has the dest ``GROUP.FIELD`` (``em.cost_weight``; see
:mod:`.parser`); :func:`chosen` collects the fields the user set, leaving the others to the class.
"""

from __future__ import annotations

from pathlib import Path

from ..errors import UsageError


def chosen(args, group: str) -> dict:
    """The fields of the settings ``group`` (``"em"``, ``"dynamics"``, ``"gps"``) that the user's flags set."""
    return {dest.partition(".")[2]: value for dest, value in vars(args).items()
            if dest.startswith(group + ".") and value is not None}


def printed(result) -> int:
    """Print the lines of an entry point's result (its ``summary_lines()``); the status 0."""
    print("\n".join(result.summary_lines()))
    return 0


def cmd_rollout(args) -> int:
    from ..evaluation.rollout_task import rollout_task

    return printed(rollout_task(args.task, args.out, controller=args.controller, n=args.n, variance=args.variance,
                                seed=args.seed, condition=args.condition))


def cmd_em(args) -> int:
    from ..em.run_task import run_em_task

    return printed(run_em_task(args.task, args.out, iterations=args.iterations, condition=args.condition,
                               start=args.start, variance=args.variance, settings=chosen(args, "em"),
                               dynamics=chosen(args, "dynamics"), progress=not args.quiet))


def cmd_run(args) -> int:
    from ..gps.run_task import run_gps_task

    return printed(run_gps_task(args.task, args.out, args.algorithm, iterations=args.iterations,
                                condition=args.condition, settings=chosen(args, "gps"), from_dir=args.from_dir,
                                em_iterations=args.em_iterations, step_rule=args.step_rule,
                                step_input=args.step_input, progress=not args.quiet))


def cmd_evaluate(args) -> int:
    from ..study.evaluate_run import evaluate_run

    return printed(evaluate_run(args.run_dir, n_dists=args.n_dists, n_rollouts=args.n_rollouts,
                                test_seed=args.test_seed, test_spread=args.test_spread, noise=args.noise,
                                out=args.out))


def cmd_reproduce(args) -> int:
    from ..study import StudyConfig, reproduce

    if args.seeds is not None and args.seeds < 1:
        raise UsageError(f"--seeds: must be at least 1, got {args.seeds}")
    if args.jobs is not None and args.jobs < 1:
        raise UsageError(f"--jobs: must be at least 1, got {args.jobs}")
    from ..config import load_task
    from ..study.reproduce import DEFAULT_TASK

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
    from ..study.reproduce import default_jobs
    from ..study.sweep import load_sweep, run_sweep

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
    from ..bench import markdown, run_bench, write_results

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
