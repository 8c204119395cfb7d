"""The reproduction study (SPEC §10): every variant on the same seeds and the same test set, one summary.

:func:`reproduce` runs the cells (:mod:`.cells`) — the baselines first, then the EM-GPS rows from
their controllers — in a process pool, evaluates the exact-model optimum and the noise-blind LQR
on the same test set, and writes ``OUT/summary.json``, the figures and ``OUT/report.md``.
Finished cells are kept: a re-run (or a run with more seeds) only computes what is missing; a
folder that holds a study with another configuration is refused.
"""

from __future__ import annotations

import json
import os
import time
import traceback
from contextlib import contextmanager
import multiprocessing
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np
from scipy import stats
from threadpoolctl import threadpool_limits

from ..config import Task, load_task, to_dict
from ..tasks import system_of
from ..evaluation import make_test_set, reference_evaluations
from ..evaluation.protocol import Evaluation
from ..files import check_same_run, package_versions, write_json
from .cells import cell_folder, run_cell
from .config import StudyConfig
from .report import write_figures, write_report
from .schedule import run_jobs
from .variants import variant
from ..errors import UsageError
from ..files import git_revision

DEFAULT_TASK = Path(__file__).resolve().parents[2] / "models" / "pointmass.toml"
REFERENCE_MEASURES = {
    "exact-model optimum": "the best time-varying feedback on x̃ (exact model)",
    "noise-blind LQR": "exact-model LQR that ignores the measurement noise",
    "noise-aware iLQG": "iLQG on the simulator's derivatives, planning for the noise on x̃ (SPEC §12)",
    "noise-blind iLQR": "iLQR on the simulator's derivatives that ignores the measurement noise",
}
"""What each yardstick row measures (the names are the systems' :attr:`~emgps_casadi.tasks.System.reference_names`)."""
def default_jobs() -> int:
    """Worker processes when none are asked for: the machine's cores, at most 4."""
    return max(1, min(4, os.cpu_count() or 1))


def _cell_job(args):
    task_dict, name, seed, config_dict, out = args
    from ..config import task_from_dict

    try:
        cfg = dict(config_dict)
        cfg["seeds"], cfg["variants"] = tuple(cfg["seeds"]), tuple(cfg["variants"])
        with _one_thread():
            return name, seed, run_cell(task_from_dict(task_dict), name, seed, StudyConfig(**cfg), Path(out)), None
    except Exception:  # a failed cell is reported in the summary; the other cells go on
        return name, seed, None, traceback.format_exc()


@contextmanager
def _one_thread():
    """One BLAS and one torch thread: the algebra is small, and the workers already use every core."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        with threadpool_limits(limits=1):
            yield
    finally:
        torch.set_num_threads(threads)


def _confidence_interval(values, n: int) -> list | None:
    """Return the 95 % t-interval of the mean success count over seeds, clipped to ``[0, n]``."""
    values = np.asarray(values, float)
    if values.size < 2:
        return None
    half = stats.t.ppf(0.975, values.size - 1) * values.std(ddof=1) / np.sqrt(values.size)
    return [float(max(0.0, values.mean() - half)), float(min(n, values.mean() + half))]


def aggregate(results: dict, references: dict, config: StudyConfig, attempts: dict | None = None) -> dict:
    """Return the per-variant rows of ``summary.json`` from the cells' results (see :func:`reproduce`).

    Each row says over how many of the seeds asked for it averages (``seeds`` against
    ``seeds_asked``: a failed cell is left out, not hidden) and how often each cell was run
    (``attempts``, the scheduler's one retry included).
    """
    rows = {}
    attempts = {} if attempts is None else attempts
    for name in config.variants:
        cells = [results[name][s] for s in config.seeds if results.get(name, {}).get(s)]
        tries = {str(s): int(attempts.get(name, {}).get(s, 1)) for s in config.seeds}
        if not cells:
            rows[name] = {"failed": True, "seeds": [], "seeds_asked": len(config.seeds), "attempts": tries}
            continue
        evs = [Evaluation.from_dict(c["policy"]) for c in cells]
        counts = [int(e.success.sum()) for e in evs]
        n = evs[0].n_experiments
        costs = np.concatenate([e.cost_to_go for e in evs])
        q1, med, q3 = np.percentile(costs, [25, 50, 75])
        row = {
            "success": {"mean": float(np.mean(counts)), "per_seed": counts, "n_experiments": n,
                        "ci95": _confidence_interval(counts, n)},
            "success_rate": float(np.mean(counts) / n),
            "cost_median": float(med), "cost_q1": float(q1), "cost_q3": float(q3),
            "cost_median_per_seed": [float(np.median(e.cost_to_go)) for e in evs],
            "cost_mean": float(costs.mean()),
            "action_var": float(np.mean([e.summary()["action_var"] for e in evs])),
            "final_distance_mean": float(np.mean([e.final_distance.mean() for e in evs])),
            "learning_samples": int(np.mean([c["learning_samples"] for c in cells])),
            "local_controllers": {"success": float(np.mean([c["local"]["success"] for c in cells])),
                                  "n_experiments": int(cells[0]["local"]["n_experiments"]),
                                  "cost_median": float(np.median([c["local"]["cost_median"] for c in cells]))},
            "learning_curve": [[p["learning_samples"], [c["learning_curve"][i]["success_rate"] for c in cells]]
                               for i, p in enumerate(cells[0]["learning_curve"])],
            "train_seconds": float(np.mean([c["train_seconds"] for c in cells])),
            "seeds": [c["seed"] for c in cells],
            "seeds_asked": len(config.seeds),
            "attempts": tries,
            "measures": variant(name).describe(config),
        }
        if all("tested_gain" in c for c in cells):  # lacking in an older run's cells and where the test reads no action
            row["tested_gain_per_seed"] = {str(c["seed"]): c["tested_gain"] for c in cells}
        if variant(name).is_emgps:
            row["loglik"] = {str(c["seed"]): c["loglik"] for c in cells}
            row["theorem1"] = {str(c["seed"]): c["theorem1"] for c in cells}
        rows[name] = row
    for name, ev in references.items():
        s = ev.summary()
        rows[name] = {"success": {"mean": float(s["success"]), "per_seed": [s["success"]],
                                  "n_experiments": s["n_experiments"], "ci95": None},
                      "success_rate": s["success_rate"], "cost_median": s["cost_median"], "cost_q1": s["cost_q1"],
                      "cost_q3": s["cost_q3"], "cost_mean": s["cost_mean"], "action_var": s["action_var"],
                      "final_distance_mean": s["final_distance_mean"], "learning_samples": 0,
                      "measures": REFERENCE_MEASURES.get(name, name)}
    return rows


def reproduce(out, config: StudyConfig | None = None, task: Task | None = None, jobs: int | None = None,
              progress: bool = False) -> dict:
    """Run the study into ``out`` and return ``summary.json``'s content.

    Parameters
    ----------
    out : output folder (resumable)
    config : StudyConfig (default: the full study)
    task : the task (default ``models/pointmass.toml``)
    jobs : worker processes (default: the machine's cores, at most 4)
    progress : print one line per finished cell
    """
    config = StudyConfig() if config is None else config
    task = load_task(DEFAULT_TASK) if task is None else task
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out: {out} exists and is not a folder")
    out.mkdir(parents=True, exist_ok=True)
    meta = {"config": {k: v for k, v in config.to_dict().items() if k not in ("seeds", "variants")},
            "task": to_dict(task)}
    meta_path = out / "study.json"
    if meta_path.exists():
        check_same_run(json.loads(meta_path.read_text()), meta, what="study")
    write_json(meta_path, meta)
    t_start = time.perf_counter()
    revision = git_revision()  # the code the cells ran, not whatever is checked out when they end
    test_set = make_test_set(task, config.n_dists, config.test_spread, config.test_seed)
    write_json(out / "test_set.json", test_set.to_dict())
    jobs = default_jobs() if jobs is None else int(jobs)
    results: dict = {}
    failures = []
    attempts: dict = {}
    finished, refs, ref_seconds = _run_cells(task, config, out, test_set, jobs, progress)
    for name, seed, result, error, tries in finished:
        attempts.setdefault(name, {})[seed] = tries
        if error is None:
            results.setdefault(name, {})[seed] = result
        else:
            failures.append({"variant": name, "seed": seed, "error": error.strip().splitlines()[-1]})
            (cell_folder(out, name, seed)).mkdir(parents=True, exist_ok=True)
            (cell_folder(out, name, seed) / "error.txt").write_text(error)
    names = system_of(task).reference_names
    references = {names["oracle"]: refs["oracle"], names["lqr"]: refs["lqr"]}
    summary = {
        "variants": aggregate(results, references, config, attempts),
        "failed_cells": failures,
        "config": config.to_dict(),
        "task": to_dict(task),
        "test_set": test_set.to_dict(),
        "versions": package_versions(),
        "git_revision": revision,
        "seconds": {"total": time.perf_counter() - t_start, "references": ref_seconds},
    }
    write_json(out / "summary.json", summary)
    figures = write_figures(out, summary, config, references)
    write_report(out, summary, figures)
    return summary


def _references_job(task_dict, test_set_dict, n_rollouts, seed):
    from ..config import task_from_dict
    from ..evaluation.protocol import TestSet

    t0 = time.perf_counter()
    with _one_thread():
        refs = reference_evaluations(task_from_dict(task_dict), TestSet.from_dict(test_set_dict), n_rollouts, seed=seed)
    return refs, time.perf_counter() - t0


def study_job(kind, *args):
    """Run one job of a study or a sweep in a worker: ``("cell", *cell args)`` or ``("refs", *reference args)``.

    Returns ``(result, traceback or None)``, the references' result ``(evaluations, seconds)``: a
    failure is reported (and retried) by the scheduler.
    """
    if kind == "cell":
        _, _, result, error = _cell_job(args)
        return result, error
    try:
        return _references_job(*args), None
    except Exception:
        return None, traceback.format_exc()


def cell_jobs(task, config, out) -> tuple[dict, dict]:
    """Return ``(jobs, depends)`` of a study's cells for :func:`~.schedule.run_jobs`, keyed ``("cell", variant, seed)``.

    An EM-GPS cell depends on its baseline's cell when the baseline is one of the variants.
    """
    jobs, depends = {}, {}
    for name in config.variants:
        for seed in config.seeds:
            jobs[("cell", name, seed)] = ("cell", to_dict(task), name, seed, config.to_dict(), str(out))
            if variant(name).start_from in config.variants:
                depends[("cell", name, seed)] = ("cell", variant(name).start_from, seed)
    return jobs, depends


@contextmanager
def process_pool(jobs: int):
    """A pool of ``jobs`` spawned workers (fresh: no torch or CasADi state forked from the parent), or
    ``None`` (run in this process) for one job."""
    if jobs == 1:
        yield None
        return
    with ProcessPoolExecutor(jobs, mp_context=multiprocessing.get_context("spawn")) as pool:
        yield pool


def _run_cells(task, config, out, test_set, jobs, progress):
    """Run every cell and the references; return ``(finished cells, references, their seconds)``.

    One pool runs everything: the references and the baselines from the start, and each EM-GPS
    cell as soon as the baseline it starts from has finished, so no core waits for a stage to end
    and each worker builds its graphs once; a failed cell is retried once.
    """
    jobs_, depends = cell_jobs(task, config, out)
    jobs_[("refs",)] = ("refs", to_dict(task), test_set.to_dict(), config.n_rollouts, config.test_seed)

    def report(o):
        if progress and o.key[0] == "cell":
            _, name, seed = o.key
            summary = None if o.error else o.result["policy"]["summary"]
            state = "failed: " + o.error.strip().splitlines()[-1] if o.error else \
                f"policy success {summary['success']}/{summary['n_experiments']}"
            print(f"  {name} (seed {seed}): {state}", flush=True)

    with process_pool(min(jobs, len(jobs_))) as pool:
        outcomes = run_jobs(pool, study_job, jobs_, depends, retries=1, report=report)
    refs = outcomes.pop(("refs",))
    if refs.error:
        raise RuntimeError(f"the references (exact-model optimum, noise-blind LQR) failed:\n{refs.error}")
    done = [(name, seed, o.result, o.error, o.attempts) for (_, name, seed), o in outcomes.items()]
    return done, *refs.result
