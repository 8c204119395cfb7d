"""The ``emgps`` command line: ``emgps rollout``, ``emgps em`` and ``emgps run``."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from . import __version__
from .files import write_json


def cmd_rollout(args) -> int:
    from .config import load_task
    from .controllers import LinearGaussianController
    from .envs import PointMass, exact_linear_dynamics
    from .evaluation.plots import plot_trajectories
    from .rollouts import sample_rollouts
    from .trajopt import finite_horizon_lqr

    task = load_task(args.task)
    env = PointMass(task)
    K = task.horizon
    if args.controller == "zero":
        controller = LinearGaussianController.constant(K, task.nx, task.nu, variance=args.variance)
    else:
        A, B, c = exact_linear_dynamics(task)
        controller = finite_horizon_lqr(A, B, c, env.cost, K, variance=args.variance)
    conditions = range(len(task.conditions)) if args.condition is None else [args.condition]
    traj = sample_rollouts(env, controller, conditions, args.n, seed=args.seed)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    traj.save(out / "rollouts.npz")
    fig = plot_trajectories(traj, task.cost.x_target, title=f"{task.name}: {args.controller} controller")
    fig.savefig(out / "trajectories.png", dpi=110)
    dist = np.linalg.norm(traj.states[:, -1, :2] - np.asarray(task.cost.x_target[:2]), axis=1)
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
    print(f"results in {out}/ (rollouts.npz, trajectories.png, summary.json)")
    return 0


def cmd_em(args) -> int:
    from .config import load_task
    from .dynamics import DynamicsSettings
    from .em import EMSettings, EMTrajectoryOptimizer
    from .envs import PointMass, drift_controller, exact_linear_dynamics
    from .evaluation.plots import plot_em_history
    from .trajopt import finite_horizon_lqr

    task = load_task(args.task)
    env = PointMass(task)
    if args.start == "drift":
        controller0 = drift_controller(task, variance=args.variance)
    else:
        A, B, c = exact_linear_dynamics(task)
        controller0 = finite_horizon_lqr(A, B, c, env.cost, task.horizon, variance=args.variance)
    preset = EMSettings.paper if args.step_rule == "paper" else EMSettings
    chosen = {k: v for k, v in dict(
        mode=args.mode, covariance_update=args.covariance_update, temperature=args.temperature,
        noise_aware=args.noise_aware, latent=args.latent, inner_iterations=args.inner_iterations,
        newton_steps=args.newton_steps,
    ).items() if v is not None}
    settings = preset(rollouts_per_condition=args.rollouts, evaluation_rollouts=args.eval_rollouts, seed=args.seed,
                      **chosen)
    dynamics = DynamicsSettings.for_task(task, method=args.dynamics)
    opt = EMTrajectoryOptimizer(env.cost, settings, cost_channel=dynamics.cost_channel)
    out = Path(args.out)
    conditions = None if args.condition is None else [args.condition]
    _, records = opt.run(env, controller0, args.iterations, dynamics_settings=dynamics,
                         conditions=conditions, out_dir=out, progress=not args.quiet)
    fig = plot_em_history(records, title=f"{task.name}: EM, {settings.step_rule} step, mode {settings.mode}")
    fig.savefig(out / "em_history.png", dpi=110)
    first = np.mean([r.true_cost for r in records if r.iteration == 0])
    last = [r for r in records if r.iteration == args.iterations]
    print(f"true cost-to-go {first:.1f} -> {np.mean([r.true_cost for r in last]):.1f} after {args.iterations} EM "
          f"iterations ({settings.step_rule} step, {settings.mode} mode); success "
          + ", ".join(f"condition {r.condition}: {r.success_rate:.0%}" for r in last))
    for r in last:
        if r.reference:
            print(f"  condition {r.condition}: exact-model optimum {r.reference['oracle']:.1f}, "
                  f"noise-blind LQR {r.reference['lqr']:.1f} (expected costs)")
    print(f"results in {out}/ (history.json, controllers.npz, rollouts_*.npz, em_history.png)")
    return 0


def cmd_run(args) -> int:
    from .config import load_task
    from .envs import PointMass
    from .evaluation.learning_curves import plot_gps_history
    from .gps import GPSSettings, run_gps

    task = load_task(args.task)
    if args.iterations is not None and args.iterations < 1:
        raise ValueError(f"--iterations: must be at least 1, got {args.iterations}")
    chosen = {k: v for k, v in dict(
        identification=args.identification, rollouts_per_condition=args.rollouts,
        evaluation_rollouts=args.eval_rollouts, initialisation=args.init, initial_variance=args.variance,
    ).items() if v is not None}
    settings = GPSSettings(algorithm=args.algorithm, seed=args.seed, **chosen)
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out: {out} exists and is not a folder")
    conditions = None if args.condition is None else [args.condition]
    res = run_gps(PointMass(task), settings, iterations=args.iterations, conditions=conditions, out_dir=out,
                  progress=not args.quiet)
    fig = plot_gps_history(res.records, title=f"{task.name}: {settings.algorithm} ({settings.identification} fit)")
    fig.savefig(out / "learning_curve.png", dpi=110)
    last_it = max(r.iteration for r in res.records)
    for r in (r for r in res.records if r.iteration == last_it):
        ref = f" (exact-model optimum {r.reference['oracle']:.1f}, noise-blind LQR {r.reference['lqr']:.1f})" \
            if r.reference else ""
        print(f"condition {r.condition} after {last_it} iterations: local controller {r.controller['true_cost']:.1f}, "
              f"global policy {r.policy['true_cost']:.1f}{ref}; policy success {r.policy['success_rate']:.0%}, "
              f"final distance {r.policy['final_distance']:.2f}")
    print(f"results in {out}/ (history.json, controllers.npz, policy.pt, learning_curve.png)")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="emgps", description="EM-based Guided Policy Search on the noisy point mass (emgps-casadi)."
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
        choices=("zero", "lqr"),
        default="lqr",
        help="zero: zero-mean actions; lqr: finite-horizon LQR on the exact linear point mass (default)",
    )
    p.add_argument("--n", type=int, default=10, help="rollouts per condition (default 10)")
    p.add_argument("--condition", type=int, default=None, help="only this condition (default: all)")
    p.add_argument("--variance", type=float, default=0.01, help="exploration variance of the controller (default 0.01)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--out", default="results/rollout", help="output folder (default results/rollout)")
    p.set_defaults(func=cmd_rollout)

    from .dynamics.settings import METHODS
    from .em.settings import COVARIANCE_UPDATES, LATENTS, OBSERVATION_MODES, STEP_RULES

    p = sub.add_parser(
        "em",
        help="run the EM loop (sample, refit, EM, evaluate) on a task",
        description="Run EM trajectory optimisation on the true, noisily measured system: every "
        "iteration samples rollouts, refits the dynamics with the true states latent, takes an EM "
        "step and measures the controller on fresh rollouts. Writes DIR/history.json, "
        "DIR/controllers.npz, the rollouts and DIR/em_history.png; an interrupted run resumes.",
    )
    p.add_argument("task", help="task file, e.g. models/pointmass.toml")
    p.add_argument("--step-rule", choices=STEP_RULES, default="newton",
                   help="newton: Newton-accelerated EM on the mean parameters, Σ shrunk (default); "
                        "paper: the full M-step and the information-matrix update, with the paper's "
                        "temperature 1 and a noise-blind closed loop unless those flags say otherwise")
    p.add_argument("--mode", choices=OBSERVATION_MODES, default=None, help="observation mode (default quadratic)")
    p.add_argument("--covariance-update", choices=COVARIANCE_UPDATES, default=None,
                   help="covariance update (default: shrink with --step-rule newton, information with paper)")
    p.add_argument("--temperature", type=float, default=None,
                   help="λ-1 of the quadratic mode (default 0.01 with newton, 1 with paper)")
    p.add_argument("--noise-aware", action=argparse.BooleanOptionalAction, default=None,
                   help="plan with the measurement noise F ϖ Fᵀ of feedback on measured states (default: on with newton)")
    p.add_argument("--latent", choices=LATENTS, default=None, help="auxiliary function of the M-step (default state)")
    p.add_argument("--inner-iterations", type=int, default=None, help="EM iterations on each fitted model (default 1)")
    p.add_argument("--newton-steps", type=int, default=None, help="Newton steps per EM iteration (default 5)")
    p.add_argument("--dynamics", choices=METHODS, default="latent-ipopt", help="identification method (default latent-ipopt)")
    p.add_argument("--start", choices=("drift", "lqr"), default="drift",
                   help="initial controller: drift (no feedback, reaches the target at the end) or exact-model lqr")
    p.add_argument("--variance", type=float, default=0.5, help="initial controller covariance (default 0.5)")
    p.add_argument("--iterations", type=int, default=9, help="EM iterations (default 9, as the paper)")
    p.add_argument("--rollouts", type=int, default=10, help="rollouts per condition and iteration (default 10)")
    p.add_argument("--eval-rollouts", type=int, default=100, help="fresh rollouts per evaluation (default 100)")
    p.add_argument("--condition", type=int, default=None, help="only this condition (default: all)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--out", default="results/em", help="output folder (default results/em)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_em)

    from .gps.settings import ALGORITHMS, IDENTIFICATIONS, INITIALISATIONS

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
    p.add_argument("--algorithm", choices=ALGORITHMS, required=True,
                   help="gps-pi: PI²-GPS; gps-ilqg: PILQR-GPS; gps-md: mirror-descent GPS")
    p.add_argument("--iterations", type=int, default=None, help="iterations (default: the task file's)")
    p.add_argument("--identification", choices=IDENTIFICATIONS, default=None,
                   help="dynamics fit: gps (regression on the measured states, default) or noise-aware")
    p.add_argument("--rollouts", type=int, default=None, help="rollouts per condition and iteration (default: 20, gps-pi 30)")
    p.add_argument("--eval-rollouts", type=int, default=None, help="fresh rollouts per evaluation (default 50)")
    p.add_argument("--init", choices=INITIALISATIONS, default=None, help="initial local controller (default: zero for gps-ilqg and gps-md, drift for gps-pi)")
    p.add_argument("--variance", type=float, default=None, help="initial controller covariance (default: 5 for gps-ilqg and gps-md, 1 for gps-pi)")
    p.add_argument("--condition", type=int, default=None, help="only this condition (default: all)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--out", default="results/gps", help="output folder (default results/gps)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_run)
    return parser


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    from .config import ConfigError

    try:
        return args.func(args)
    except (ConfigError, ValueError) as err:
        print(f"emgps {args.command}: error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
