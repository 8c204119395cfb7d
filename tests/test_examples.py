"""The scripted studies run end to end in their quick mode."""

import importlib.util
import json
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def load(name):
    spec = importlib.util.spec_from_file_location(name, ROOT / "examples" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_em_observation_modes_quick(tmp_path):
    study = load("em_observation_modes")
    assert study.main(["--quick", "--out", str(tmp_path), "--modes", "quadratic", "data", "--rollouts", "8"]) == 0
    results = json.loads((tmp_path / "results.json").read_text())
    assert set(results) == {"quadratic", "data"}
    for mode, res in results.items():
        its = [r["iteration"] for r in res["records"]]
        assert its == [0, 1, 2], mode
    table = (tmp_path / "em_observation_modes.md").read_text()
    assert "### mode `quadratic`" in table and "| 2 |" in table


def test_em_optimum_quick(tmp_path):
    study = load("em_optimum")
    assert study.main(["--quick", "--out", str(tmp_path)]) == 0
    results = json.loads((tmp_path / "results.json").read_text())
    exact = results["exact_model"]
    assert set(exact) == {"oracle", "lqr/newton", "lqr/paper", "drift/newton", "drift/paper"}
    # one Newton-accelerated iteration from the LQR already beats the paper's iteration there
    assert exact["lqr/newton"][-1]["expected_cost"] < exact["lqr/paper"][-1]["expected_cost"]
    for start in ("lqr", "drift"):
        (run,) = results["true_system"][start]
        assert [r["iteration"] for r in run] == [0, 1]
    assert "## EM on the true system" in (tmp_path / "em_optimum.md").read_text()
    assert (tmp_path / "em_optimum.png").stat().st_size > 10_000
