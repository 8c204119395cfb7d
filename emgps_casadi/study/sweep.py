"""``emgps study SWEEP.toml``: a grid of studies (task files × noise levels × horizons), on a pool or a Dask cluster.

A sweep file names the grid and the study settings; every grid point is a study folder of its
own (``OUT/points/<task>_noise<ϖ>_K<K>/``, with ``study.json``, ``test_set.json`` and the same
per-cell artifacts as :func:`~.reproduce.reproduce`), and every cell (variant × seed) and each
point's references are independent jobs: EM-GPS cells wait only for their baseline cell. Jobs
run on a local process pool (the default) or on a Dask distributed cluster
(``--executor dask``: the scheduler at ``--address``, or a ``LocalCluster`` of ``--jobs`` workers
on loopback). Finished cells are skipped on a re-run; a failed job is retried once, then
reported. The results table (``OUT/sweep.json``, ``OUT/sweep.md``) holds no timings, so two runs of
one sweep give the same table whatever executed them::

    seeds = [0, 1, 2]
    variants = ["GPS:MD", "EM-GPS:MD"]
    tasks = ["models/pointmass.toml"]      # relative to the sweep file
    measurement_variances = [0.1, 0.3]     # ϖ, the measurement-noise variances
    horizons = [30]
    quick = false                          # start from StudyConfig.quick() instead of the full study

    [study]                                # any StudyConfig field (not seeds or variants)
    em_iterations = 5
"""

from __future__ import annotations

import dataclasses
import json
from contextlib import contextmanager
from pathlib import Path

from ..config import load_task, to_dict, tomllib
from ..errors import UsageError
from ..evaluation import make_test_set
from ..files import check_same_run, write_json
from .config import StudyConfig
from .reproduce import aggregate, cell_jobs, default_jobs, process_pool, study_job
from .schedule import run_jobs
from .variants import VARIANTS

SWEEP_KEYS = {"seeds", "variants", "tasks", "measurement_variances", "horizons", "quick", "study"}
EXECUTORS = ("local", "dask")


@dataclasses.dataclass(frozen=True)
class Sweep:
    """A parsed sweep file (see the module docstring)."""

    tasks: tuple
    measurement_variances: tuple
    horizons: tuple
    config: StudyConfig

    def points(self):
        """Return ``[(name, task file stem, task)]``, one per grid point, in the file's order."""
        out = []
        for path in self.tasks:
            base = load_task(path)
            for v in self.measurement_variances:
                for K in self.horizons:
                    stem = Path(path).stem
                    out.append((f"{stem}_noise{v:g}_K{K}", stem, base.replace(noise__variance=v, horizon=K)))
        return out


def _list(data, key, kind, default=None):
    value = data.get(key, default)
    if not isinstance(value, list) or not value or not all(isinstance(v, kind) and not isinstance(v, bool)
                                                           for v in value):
        raise UsageError(f"{key}: must be a non-empty list of {kind.__name__ if isinstance(kind, type) else 'numbers'}"
                         f", got {value!r}")
    return tuple(value)


def load_sweep(path) -> Sweep:
    """Return the :class:`Sweep` of a TOML file; an unknown key or a bad value is a one-line UsageError."""
    path = Path(path)
    if not path.is_file():
        raise UsageError(f"{path}: no such sweep file")
    try:
        data = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as err:
        raise UsageError(f"{path}: not valid TOML ({err})") from err
    unknown = sorted(set(data) - SWEEP_KEYS)
    if unknown:
        raise UsageError(f"{path}: unknown key {unknown[0]!r} (known: {', '.join(sorted(SWEEP_KEYS))})")
    names = {v.name for v in VARIANTS}
    variants = _list(data, "variants", str)
    for v in variants:
        if v not in names:
            raise UsageError(f"variants: unknown variant {v!r} (known: {', '.join(sorted(names))})")
    seeds = _list(data, "seeds", int, [0])
    tasks = tuple(str((path.parent / t).resolve()) for t in _list(data, "tasks", str))
    for t in tasks:
        if not Path(t).is_file():
            raise UsageError(f"tasks: no such task file {t}")
    variances = tuple(float(v) for v in _list(data, "measurement_variances", (int, float)))
    horizons = _list(data, "horizons", int)
    if any(v < 0 for v in variances) or any(K < 2 for K in horizons):
        raise UsageError(f"measurement_variances must be ≥ 0 and horizons ≥ 2, got {list(variances)} and {list(horizons)}")
    quick = data.get("quick", False)
    if not isinstance(quick, bool):
        raise UsageError(f"quick: must be true or false, got {quick!r}")
    study = data.get("study", {})
    fields = {f.name for f in dataclasses.fields(StudyConfig)} - {"seeds", "variants"}
    if not isinstance(study, dict) or set(study) - fields:
        bad = sorted(set(study) - fields) if isinstance(study, dict) else study
        raise UsageError(f"study: unknown setting {bad[0] if isinstance(bad, list) else bad!r} "
                         f"(known: {', '.join(sorted(fields))})")
    base = StudyConfig.quick() if quick else StudyConfig()
    config = base.replace(seeds=seeds, variants=variants, **study)
    return Sweep(tasks, variances, horizons, config)


@contextmanager
def _executor(kind: str, jobs: int, address: str | None):
    if kind not in EXECUTORS:
        raise UsageError(f"--executor: unknown executor {kind!r} (choose from {', '.join(EXECUTORS)})")
    if kind == "local":
        with process_pool(jobs) as pool:
            yield pool
        return
    try:
        from distributed import Client, LocalCluster
    except ImportError as err:
        raise UsageError("--executor dask needs the distributed package (pip install distributed)") from err
    if address:
        with Client(address) as client:
            yield client.get_executor()
        return
    with LocalCluster(n_workers=jobs, threads_per_worker=1, processes=True, host="127.0.0.1",
                      dashboard_address=None) as cluster, Client(cluster) as client:
        yield client.get_executor()


def run_sweep(sweep: Sweep, out, executor: str = "local", jobs: int | None = None, address: str | None = None,
              progress=None) -> dict:
    """Run every grid point's cells and references; write and return ``OUT/sweep.json``'s content.

    ``jobs``: local workers, or the LocalCluster's (default: the cores, at most 4).
    """
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out: {out} exists and is not a folder")
    config = sweep.config
    jobs_, depends, points = {}, {}, {}
    for name, stem, task in sweep.points():
        folder = out / "points" / name
        folder.mkdir(parents=True, exist_ok=True)
        meta = {"config": {k: v for k, v in config.to_dict().items() if k not in ("seeds", "variants")},
                "task": to_dict(task)}
        if (folder / "study.json").exists():
            check_same_run(json.loads((folder / "study.json").read_text()), meta, what="study")
        write_json(folder / "study.json", meta)
        test_set = make_test_set(task, config.n_dists, config.test_spread, config.test_seed)
        write_json(folder / "test_set.json", test_set.to_dict())
        points[name] = (task, stem)
        jobs_[("refs", name)] = ("refs", to_dict(task), test_set.to_dict(), config.n_rollouts, config.test_seed)
        cells, deps = cell_jobs(task, config, folder)
        jobs_.update({("cell", name, v, seed): args for (_, v, seed), args in cells.items()})
        depends.update({("cell", name, v, seed): ("cell", name, d[1], d[2]) for (_, v, seed), d in deps.items()})

    def report(o):
        if progress is not None:
            state = "done" if o.error is None else "failed: " + o.error.strip().splitlines()[-1]
            retried = " (after a retry)" if o.attempts > 1 else ""
            progress(f"{' '.join(str(k) for k in o.key[1:])}: {state}{retried}")

    with _executor(executor, default_jobs() if jobs is None else int(jobs), address) as ex:
        outcomes = run_jobs(ex, study_job, jobs_, depends, retries=1, report=report)
    rows, failures = [], []
    for name, (task, stem) in points.items():
        results = {}
        for (kind, point, *rest), o in outcomes.items():
            if point != name or kind != "cell":
                continue
            v, seed = rest
            if o.error is None:
                results.setdefault(v, {})[seed] = o.result
            else:
                failures.append({"point": name, "variant": v, "seed": seed, "error": o.error.strip().splitlines()[-1],
                                 "attempts": o.attempts})
        refs = outcomes[("refs", name)]
        references = {} if refs.error else {"exact-model optimum": refs.result[0]["oracle"],
                                            "noise-blind LQR": refs.result[0]["lqr"]}
        for v, row in aggregate(results, references, config).items():
            if row.get("failed"):
                rows.append({"point": name, "variant": v, "failed": True})
                continue
            rows.append({"point": name, "task": stem,
                         "measurement_variance": task.noise.variance, "horizon": task.horizon, "variant": v,
                         "success_mean": row["success"]["mean"], "success_per_seed": row["success"]["per_seed"],
                         "n_experiments": row["success"]["n_experiments"], "cost_median": row["cost_median"],
                         "final_distance_mean": row["final_distance_mean"]})
    summary = {"rows": rows, "failed": failures, "config": config.to_dict(), "tasks": list(sweep.tasks),
               "measurement_variances": list(sweep.measurement_variances), "horizons": list(sweep.horizons)}
    write_json(out / "sweep.json", summary)
    (out / "sweep.md").write_text(sweep_table(rows))
    return summary


def sweep_table(rows: list[dict]) -> str:
    """Return the sweep's rows as a markdown table."""
    lines = ["| point | variant | success (mean) | per seed | cost median | final distance |",
             "|---|---|---:|---|---:|---:|"]
    for r in rows:
        if r.get("failed"):
            lines.append(f"| {r['point']} | {r['variant']} | failed | | | |")
            continue
        lines.append(f"| {r['point']} | {r['variant']} | {r['success_mean']:.1f} / {r['n_experiments']} | "
                     f"{', '.join(str(c) for c in r['success_per_seed'])} | {r['cost_median']:.1f} | "
                     f"{r['final_distance_mean']:.2f} |")
    return "\n".join(lines) + "\n"
