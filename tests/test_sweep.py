"""Sweeps of studies: the job scheduler (dependencies, one retry), the sweep file's checks, and one
small sweep run on a local process pool and on a Dask ``LocalCluster`` giving the same table."""

import json

import pytest

from emgps_casadi.cli import main
from emgps_casadi.errors import UsageError
from emgps_casadi.study.schedule import run_jobs
from emgps_casadi.study.sweep import load_sweep, run_sweep

TASK = "../models/pointmass.toml"


def test_jobs_wait_for_their_dependency_retry_once_and_report_what_was_not_run():
    calls = []

    def fn(key, fail_times):
        calls.append(key)
        if calls.count(key) <= fail_times:
            return None, f"Traceback\nRuntimeError: {key} broke"
        return key.upper(), None

    jobs = {"a": ("a", 0), "b": ("b", 1), "c": ("c", 5), "d": ("d", 0), "e": ("e", 0)}
    out = run_jobs(None, fn, jobs, depends={"b": "a", "d": "c", "e": "d"}, retries=1)
    assert calls.index("a") < calls.index("b")
    assert out["a"].result == "A" and out["b"].result == "B" and out["b"].attempts == 2  # retried, then fine
    assert out["c"].error.endswith("c broke") and out["c"].attempts == 2  # retried once, no more
    assert out["d"].error == "not run: c failed" and out["e"].error == "not run: c failed"
    assert "d" not in calls and "e" not in calls


def write_sweep(tmp_path, body):
    """Write ``tmp_path/sweeps/tiny.toml`` beside a copy of the task files (its ``tasks`` are relative)."""
    import shutil
    from pathlib import Path

    if not (tmp_path / "models").exists():
        shutil.copytree(Path(__file__).resolve().parents[1] / "models", tmp_path / "models")
    (tmp_path / "sweeps").mkdir(exist_ok=True)
    path = tmp_path / "sweeps" / "tiny.toml"
    path.write_text(body)
    return path


TINY = f'''
seeds = [0]
variants = ["GPS:PI", "EM-GPS:PI"]
tasks = ["{TASK}"]
measurement_variances = [0.3]
horizons = [10]
quick = true

[study]
baseline_iterations = 1
em_iterations = 1
baseline_rollouts = 3
em_rollouts = 3
evaluation_rollouts = 2
n_dists = 2
n_rollouts = 2
'''


@pytest.mark.parametrize("old, new, message", [
    ('"GPS:PI", "EM-GPS:PI"', '"GPS:XX"', "variants: unknown variant 'GPS:XX'"),
    ("quick = true", "quick = true\ncolour = 1", "unknown key 'colour'"),
    ("em_iterations = 1", "em_iteratons = 1", "study: unknown setting 'em_iteratons'"),
    ("horizons = [10]", "horizons = [1]", "horizons ≥ 2"),
    ("measurement_variances = [0.3]", "measurement_variances = []", "measurement_variances: must be a non-empty list"),
])
def test_a_bad_sweep_file_is_one_line_naming_the_key(tmp_path, old, new, message):
    import re

    assert old in TINY
    with pytest.raises(UsageError, match=re.escape(message)):
        load_sweep(write_sweep(tmp_path, TINY.replace(old, new)))


@pytest.mark.slow
def test_a_sweep_on_a_dask_local_cluster_equals_the_local_pool(tmp_path):
    pytest.importorskip("distributed")
    sweep = load_sweep(write_sweep(tmp_path, TINY))
    local = run_sweep(sweep, tmp_path / "local", "local", jobs=2)
    dask = run_sweep(sweep, tmp_path / "dask", "dask", jobs=2)
    assert local["failed"] == [] and dask["failed"] == []
    assert [r["variant"] for r in local["rows"]] == ["GPS:PI", "EM-GPS:PI", "exact-model optimum", "noise-blind LQR"]
    assert local["rows"] == dask["rows"]
    assert (tmp_path / "dask" / "sweep.md").read_text() == (tmp_path / "local" / "sweep.md").read_text()
    runs = [sorted(p.name for p in (tmp_path / ex / "points" / "pointmass_noise0.3_K10" / "runs").iterdir())
            for ex in ("local", "dask")]
    assert runs[0] == runs[1] == ["EM-GPS-PI", "GPS-PI"]
    # a re-run skips the finished cells and gives the same table
    again = run_sweep(sweep, tmp_path / "local", "local", jobs=1)
    assert again["rows"] == local["rows"]
    assert json.loads((tmp_path / "local" / "sweep.json").read_text())["rows"] == local["rows"]


def test_the_study_command_names_a_bad_executor_flag(tmp_path, capsys):
    path = write_sweep(tmp_path, TINY)
    assert main(["study", str(path), "--address", "tcp://127.0.0.1:1"]) == 2
    assert "--address: only with --executor dask" in capsys.readouterr().err
