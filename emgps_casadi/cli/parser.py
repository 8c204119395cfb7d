"""The ``emgps`` parser: the commands, their flags and help texts.

A flag that sets a settings field is declared once, from the tables below: its default is left to
the settings class (``None`` here), its help is the field's docstring (or the table's text) and the
class's default (:mod:`~emgps_casadi.field_docs`), and its dest is ``GROUP.FIELD`` (``em.cost_weight``,
collected by :func:`~.commands.chosen`). :func:`~emgps_casadi.cli.main` declares the commands' flags
only when the command line names a command, so that ``emgps --help`` imports no stage of the pipeline.
"""

from __future__ import annotations

import argparse
import sys

from .. import __version__
from ..errors import UsageError
from ..field_docs import field_default, field_docs, field_help, first_sentence
from .commands import cmd_bench, cmd_em, cmd_evaluate, cmd_reproduce, cmd_rollout, cmd_run, cmd_study

# flag, settings field, its type (a string: the name of the settings module's tuple of choices), and the
# help before "(default: …)" (None: the first sentence of the field's docstring)
EM_SETTINGS = (
    ("--step-rule", "step_rule", "STEP_RULES",
     "newton: Newton-accelerated EM on the mean parameters, Σ shrunk; paper: the full M-step and the "
     "information-matrix update, with the paper's cost weight and a noise-blind closed loop unless those flags say "
     "otherwise"),
    ("--mode", "mode", "OBSERVATION_MODES", "observation mode (SPEC §6)"),
    ("--covariance-update", "covariance_update", "COVARIANCE_UPDATES", "covariance update"),
    ("--cost-weight", "cost_weight", float, None),
    ("--noise-aware", "noise_aware", bool, "plan with the measurement noise F ϖ Fᵀ of feedback on measured states"),
    ("--latent", "latent", "LATENTS", "auxiliary function of the M-step"),
    ("--inner-iterations", "inner_iterations", int, None),
    ("--newton-steps", "newton_steps", int, None),
    ("--tested-action-weight", "tested_action_weight", float, None),
    ("--clamp-to-action-bounds", "clamp_to_action_bounds", bool,
     "hold the planned mean action inside the environment's action bounds after each EM step"),
    ("--rollouts", "rollouts_per_condition", int, "rollouts per condition and iteration"),
    ("--eval-rollouts", "evaluation_rollouts", int, "fresh rollouts per evaluation"),
    ("--seed", "seed", int, "random seed"),
)
DYNAMICS_SETTINGS = (("--dynamics", "method", "METHODS", "identification method (SPEC §2.5)"),
                     ("--fit-actions", "fit_actions", "FIT_ACTIONS",
                      "the actions the dynamics are fitted on: planned (as GPS) or applied (clipped to the bounds)"))
GPS_SETTINGS = (
    ("--identification", "identification", "IDENTIFICATIONS",
     "dynamics fit: gps (regression on the measured states) or noise-aware"),
    ("--rollouts", "rollouts_per_condition", int, "rollouts per condition and iteration"),
    ("--eval-rollouts", "evaluation_rollouts", int, "fresh rollouts per evaluation"),
    ("--init", "initialisation", "INITIALISATIONS", "initial local controller"),
    ("--variance", "initial_variance", float, "initial controller covariance"),
    ("--seed", "seed", int, "random seed"),
)

EM_FLAGS = {**{field: flag for flag, field, *_ in EM_SETTINGS + DYNAMICS_SETTINGS},
            "conditions": "--condition", "initial_controllers": "--start, --variance"}
"""The ``emgps em`` flag of each setting and of each key of a run's stored configuration, so that a
message names what the user typed (an entry point's argument is its flag's ``dest``)."""

GPS_FLAGS = {**{field: flag for flag, field, *_ in GPS_SETTINGS}, "conditions": "--condition"}
"""The same for ``emgps run``."""


TASK_HELP = "task file, e.g. models/pointmass.toml or models/reacher.toml (or --task)"


def _task_argument(p, default: str | None = None) -> None:
    """Declare the task file as ``TASK`` or ``--task TASK``, alike on every command that runs a task.

    ``default``: the file a command runs without one (``None``: the task is required). :func:`task_file`
    reads the two after parsing."""
    p.add_argument("task", nargs="?", default=None,
                   help=TASK_HELP if default is None else f"{TASK_HELP}; default {default}")
    p.add_argument("--task", dest="task_flag", default=None, metavar="TASK", help="the task file, as TASK")
    p.set_defaults(task_default=default)


def task_file(args) -> str | None:
    """The task file of parsed ``args`` (from ``TASK`` or ``--task``), or ``None`` where the command has a default.

    Raises :class:`UsageError` when neither is given to a command that needs one, or both name different files."""
    positional, flag = args.task, args.task_flag
    if positional is not None and flag is not None and positional != flag:
        raise UsageError(f"TASK: given twice, as {positional!r} and as --task {flag!r}")
    task = positional if positional is not None else flag
    if task is None and args.task_default is None:
        raise UsageError("TASK: the task file is missing (e.g. models/pointmass.toml, as TASK or --task)")
    return task


def _settings_flags(p, group: str, cls, table, default=None) -> None:
    """Declare the flags of ``table`` for fields of ``cls``: dest ``group.field``, default ``None``, help
    ending in ``(default: default(field))`` (by default the class's)."""
    module, default = sys.modules[cls.__module__], default or (lambda field: field_default(cls, field))
    for flag, field, kind, text in table:
        kind = ({"choices": getattr(module, kind)} if isinstance(kind, str) else
                {"action": argparse.BooleanOptionalAction} if kind is bool else
                {"type": kind, "metavar": flag[2:].upper().replace("-", "_")})
        text = text or first_sentence(field_docs(cls).get(field, field))
        p.add_argument(flag, dest=f"{group}.{field}", default=None, help=f"{text} (default: {default(field)})", **kind)


def _rollout_flags(p) -> None:
    from ..tasks import INITIAL_CONTROLLERS

    _task_argument(p)
    p.add_argument("--controller", choices=INITIAL_CONTROLLERS, default="lqr",
                   help="zero: zero-mean actions; lqr: finite-horizon LQR on the exact linear point mass (default)")
    p.add_argument("--n", type=int, default=10, help="rollouts per condition (default 10)")
    p.add_argument("--condition", type=int, default=None, help="only this condition (default: all)")
    p.add_argument("--variance", type=float, default=0.01, help="exploration variance of the controller (default 0.01)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--out", default="results/rollout", help="output folder (default results/rollout)")


def _em_flags(p) -> None:
    from ..dynamics.settings import DynamicsSettings
    from ..em.settings import EMSettings

    _task_argument(p)
    newton, paper = EMSettings(), EMSettings.paper()

    def by_step_rule(name):  # the default under each step rule (the one of --step-rule itself: newton's)
        a, b = getattr(newton, name), getattr(paper, name)
        return f"{a}" if a == b or name == "step_rule" else f"{a} with --step-rule newton, {b} with paper"

    _settings_flags(p, "em", EMSettings, EM_SETTINGS, by_step_rule)
    _settings_flags(p, "dynamics", DynamicsSettings, DYNAMICS_SETTINGS,
                    lambda field: f"{field_default(DynamicsSettings, field)} unless the task's system sets it")
    p.add_argument("--start", choices=("drift", "lqr"), default="drift",
                   help="initial controller: drift (no feedback, reaches the target at the end) or exact-model lqr")
    p.add_argument("--variance", type=float, default=None,
                   help="initial controller covariance (default: the task's system's, System.initial_variance)")
    p.add_argument("--iterations", type=int, default=None, help="EM iterations (default: the task file's)")
    p.add_argument("--condition", type=int, default=None, help="only this condition (default: all)")
    p.add_argument("--out", default="results/em", help="output folder (default results/em)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def _run_flags(p) -> None:
    from ..em.settings import STEP_RULES, EMSettings
    from ..gps.emgps import EMGPS_ALGORITHMS
    from ..gps.settings import ALGORITHM_DEFAULTS, ALGORITHMS, GPSSettings

    _task_argument(p)
    p.add_argument("--algorithm", choices=ALGORITHMS + tuple(EMGPS_ALGORITHMS), required=True,
                   help="gps-pi: PI²-GPS; gps-ilqg: PILQR-GPS; gps-md: mirror-descent GPS; emgps-pi|ilqg|md: "
                        "EM-GPS from that baseline's local controllers (run first into DIR/baseline, or --from)")
    p.add_argument("--from", dest="from_dir", default=None,
                   help="EM-GPS only: start from the finished baseline run in this folder")
    p.add_argument("--em-iterations", type=int, default=None, help="EM-GPS only: EM iterations (default --iterations)")
    p.add_argument("--step-rule", choices=STEP_RULES, default=None, help="EM-GPS only: EM's step rule (default: "
                   f"{field_default(EMSettings, 'step_rule')}; paper: the paper's iteration)")
    p.add_argument("--step-input", action="store_true", help="EM-GPS only: the global policy also sees k/K")
    p.add_argument("--iterations", type=int, default=None, help="iterations (default: the task file's)")

    def by_algorithm(name):  # GPSSettings leaves some None: the task's system's GPS default, else the algorithm's
        if field_default(GPSSettings, name) is not None:
            return field_default(GPSSettings, name)
        values = ", ".join(f"{a} {d[name]}" for a, d in ALGORITHM_DEFAULTS.items())
        return f"the task's system's where it has one, else the algorithm's: {values}"

    _settings_flags(p, "gps", GPSSettings, GPS_SETTINGS, by_algorithm)
    p.add_argument("--condition", type=int, default=None, help="only this condition (default: all)")
    p.add_argument("--out", default="results/gps", help="output folder (default results/gps)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def _evaluate_flags(p) -> None:
    from ..study.config import StudyConfig

    p.add_argument("run_dir", help="a folder written by emgps run")
    for name in ("n_dists", "n_rollouts", "test_seed", "test_spread"):
        # the study's own test protocol (StudyConfig), so both evaluate on the same test set by default
        p.add_argument("--" + name.replace("_", "-"), type=type(field_default(StudyConfig, name)),
                       default=field_default(StudyConfig, name), help=field_help(StudyConfig, name))
    p.add_argument("--noise", type=float, default=None, help="measurement-noise variance (default: the run's task)")
    p.add_argument("--out", default=None, help="output JSON (default RUN_DIR/evaluation.json)")


def _reproduce_flags(p) -> None:
    p.add_argument("--quick", action="store_true",
                   help="a small demo study (StudyConfig.quick: 1 seed, GPS:MD and EM-GPS:MD from it, a small test "
                        "set; a task's system may have its own)")
    _task_argument(p, default="models/pointmass.toml")
    p.add_argument("--seeds", type=int, default=None,
                   help="number of training seeds (default: the system's, 10 on the point mass, 3 on the Reacher; quick: 1)")
    p.add_argument("--jobs", type=int, default=None, help="worker processes (default: the cores, at most 4)")
    p.add_argument("--out", default=None, help="output folder (default results/reproduce[-quick])")
    p.add_argument("--quiet", action="store_true", help="no line per finished cell")


def _study_flags(p) -> None:
    p.add_argument("sweep", help="sweep file (TOML)")
    p.add_argument("--executor", choices=("local", "dask"), default="local",
                   help="local: a process pool (default); dask: a Dask distributed cluster")
    p.add_argument("--address", default=None,
                   help="the Dask scheduler, e.g. tcp://HOST:8786 (default: a LocalCluster on loopback)")
    p.add_argument("--jobs", type=int, default=None, help="local workers (default: the cores, at most 4)")
    p.add_argument("--out", default=None, help="output folder (default results/<sweep file name>)")
    p.add_argument("--quiet", action="store_true", help="no line per finished job")


def _bench_flags(p) -> None:
    p.add_argument("--quick", action="store_true",
                   help="fewer repetitions, a smaller scaling grid, a 20 s SciPy budget, no study run (about 2 min)")
    p.add_argument("--no-study", action="store_true", help="skip the emgps reproduce --quick run")
    p.add_argument("--out", default="results/bench.json", help="results file (default results/bench.json)")


# name: its function, the declaration of its flags, the flag of each setting its messages may name (None: its
# messages are printed as they are), its one-line help, its description
COMMANDS = {
    "rollout": (cmd_rollout, _rollout_flags, {}, "sample rollouts of a simple controller and plot them",
                "Sample rollouts of a zero or exact-model LQR controller on a task and write DIR/rollouts.npz, "
                "DIR/trajectories.png and DIR/summary.json."),
    "em": (cmd_em, _em_flags, EM_FLAGS, "run the EM loop (sample, refit, EM, evaluate) on a task",
           "Run EM trajectory optimisation on the true, noisily measured system: every iteration samples rollouts, "
           "refits the dynamics with the true states latent, takes an EM step and measures the controller on fresh "
           "rollouts. Writes DIR/history.json, DIR/controllers.npz, the rollouts and DIR/em_history.png; an "
           "interrupted run resumes."),
    "run": (cmd_run, _run_flags, GPS_FLAGS, "run a GPS baseline (GPS:PI, GPS:iLQG, GPS:MD) on a task",
            "Run a guided policy search baseline on the true, noisily measured system: every iteration samples "
            "rollouts, fits the dynamics (GPS-style on the measured states, or noise-aware), updates the local "
            "controllers (C-step) and trains the neural-network policy (S-step), and measures both on fresh rollouts. "
            "Writes DIR/history.json, DIR/controllers.npz (what EM starts from), DIR/policy.pt and "
            "DIR/learning_curve.png; an interrupted run resumes."),
    "evaluate": (cmd_evaluate, _evaluate_flags, {},
                 "evaluate a run's global policy on held-out initial-state distributions (SPEC §10)",
                 "Run the learned policy N(μ^L(x̃), Σ^L_k) of RUN_DIR on test initial-state distributions drawn "
                 "around the training starts, on the true noisy system, beside the exact-model optimum and the "
                 "noise-blind LQR on the same test set; writes the aggregates to JSON."),
    "reproduce": (cmd_reproduce, _reproduce_flags, None,
                  "run the paper's study: three GPS baselines, EM-GPS from each, and the departures",
                  "Run every variant of the reproduction study (GPS:PI/iLQG/MD, EM-GPS from each, and the rows that "
                  "measure this implementation's departures from the paper) on the same seeds, evaluate their "
                  "policies on the same held-out test set beside the exact-model optimum and the noise-blind LQR, "
                  "and write DIR/summary.json, DIR/report.md and the figures. Finished cells are kept on a re-run."),
    "study": (cmd_study, _study_flags, None,
              "run a sweep of studies (task files × noise levels × horizons) on a process pool or a Dask cluster",
              "Run the grid a sweep file names (see emgps_casadi.study.sweep): every grid point a study folder, every "
              "cell an independent job; finished cells are skipped on a re-run, a failed cell is retried once. "
              "Writes DIR/sweep.json and DIR/sweep.md."),
    "bench": (cmd_bench, _bench_flags, None,
              "time every stage of an EM-GPS iteration side by side (graph builds, E-step, M-step, fit, ...)",
              "Measure, in one process so that the ratios hold on a noisy machine: the graph builds, the E-step "
              "(NumPy, symbolic, pykalman), the M-step (IPOPT against SciPy with finite differences), the covariance "
              "update, one EM iteration, a dynamics fit, environment steps, a policy training, emgps reproduce "
              "--quick, and how E-step, M-step and fit grow with the horizon and the rollouts. Writes FILE.json, "
              "FILE.md and FILE_scaling.png."),
}


def build_parser(arguments: bool = True) -> argparse.ArgumentParser:
    """Return the ``emgps`` parser; ``arguments=False``: the commands without their flags (``emgps --help``)."""
    parser = argparse.ArgumentParser(
        prog="emgps", description="EM-based Guided Policy Search on noisily measured systems (emgps-casadi).")
    parser.add_argument("--version", action="version", version=f"emgps-casadi {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, (func, declare, settings, summary, description) in COMMANDS.items():
        p = sub.add_parser(name, help=summary, description=description)
        if arguments:
            declare(p)
        # an entry point's argument is named as its flag's dest (``from_dir``: --from, ``task``: TASK)
        dests = {a.dest: a.option_strings[0] if a.option_strings else a.dest.upper() for a in p._actions}
        p.set_defaults(func=func, flags=None if settings is None else {**dests, **settings})
    return parser
