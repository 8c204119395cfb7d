"""End-to-end: the `emgps` console script."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from emgps_casadi.cli import main

ROOT = Path(__file__).resolve().parents[1]


def test_rollout_lqr_writes_results(tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["rollout", str(ROOT / "models/pointmass.toml"), "--controller", "lqr", "--n", "3", "--out", str(out)]) == 0
    data = np.load(out / "rollouts.npz")
    assert data["states"].shape == (6, 31, 4)
    assert (out / "trajectories.png").stat().st_size > 10_000
    summary = json.loads((out / "summary.json").read_text())
    assert summary["median_final_distance"] < 1.5  # LQR brings the mass to the target, up to the noise
    assert "results in" in capsys.readouterr().out


def test_rollout_zero_controller_falls(tmp_path):
    out = tmp_path / "zero"
    assert main(["rollout", str(ROOT / "models/pointmass.toml"), "--controller", "zero", "--n", "2", "--out", str(out)]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["median_final_distance"] > 10


def test_bad_task_is_a_clean_error(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text("[noise]\nvariance = -1\n")
    assert main(["rollout", str(bad), "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err
    assert "noise.variance" in err and "Traceback" not in err


def test_em_runs_and_resumes(tmp_path, capsys):
    out = tmp_path / "em"
    args = ["em", str(ROOT / "models/pointmass.toml"), "--iterations", "1", "--eval-rollouts", "10",
            "--condition", "0", "--rollouts", "8", "--out", str(out), "--quiet"]
    assert main(args) == 0
    hist = json.loads((out / "history.json").read_text())
    assert hist["completed_iterations"] == 1 and [r["iteration"] for r in hist["records"]] == [0, 1]
    assert (out / "em_history.png").stat().st_size > 10_000
    assert "true cost-to-go" in capsys.readouterr().out
    # run again with one more iteration: it resumes after the completed one
    assert main(args[:3] + ["2"] + args[4:]) == 0
    hist = json.loads((out / "history.json").read_text())
    assert [r["iteration"] for r in hist["records"]] == [0, 1, 2]


@pytest.mark.parametrize("args", [["--help"], ["rollout", "--help"], ["em", "--help"]])
def test_help(args):
    res = subprocess.run([sys.executable, "-m", "emgps_casadi.cli", *args], capture_output=True, text=True)
    assert res.returncode == 0 and "usage: emgps" in res.stdout
