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


def test_run_a_gps_baseline_writes_its_artifacts_and_refuses_bad_input(tmp_path, capsys):
    out = tmp_path / "md"
    args = ["run", str(ROOT / "models/pointmass.toml"), "--algorithm", "gps-md", "--iterations", "1",
            "--rollouts", "4", "--eval-rollouts", "4", "--condition", "0", "--out", str(out), "--quiet"]
    assert main(args) == 0
    hist = json.loads((out / "history.json").read_text())
    assert hist["algorithm"] == "gps-md" and [r["iteration"] for r in hist["records"]] == [0, 1]
    for name in ("controllers.npz", "policy.pt", "policy.json", "learning_curve.png"):
        assert (out / name).exists(), name
    assert "global policy" in capsys.readouterr().out
    assert main(args[:4] + ["--iterations", "0"] + args[6:]) == 2
    assert "--iterations: must be at least 1" in capsys.readouterr().err
    (tmp_path / "file").write_text("")
    assert main(args[:-3] + ["--out", str(tmp_path / "file"), "--quiet"]) == 2
    assert "--out" in capsys.readouterr().err


@pytest.mark.parametrize("args", [["--help"], ["rollout", "--help"], ["em", "--help"], ["run", "--help"]])
def test_help(args):
    res = subprocess.run([sys.executable, "-m", "emgps_casadi.cli", *args], capture_output=True, text=True)
    assert res.returncode == 0 and "usage: emgps" in res.stdout
