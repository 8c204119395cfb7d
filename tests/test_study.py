"""The reproduction study (SPEC §10): the summary's schema, reproducibility, resume, and EM-GPS end to end."""

import json

import numpy as np
import pytest

from emgps_casadi.cli import main
from emgps_casadi.config import Task
from emgps_casadi.controllers import load_controllers
from emgps_casadi.study import StudyConfig, reproduce
from emgps_casadi.study.cells import cell_folder
from emgps_casadi.study.reproduce import aggregate
from emgps_casadi.evaluation.protocol import Evaluation

# the baselines keep their algorithm's rollout count (None), as in the full study
TINY = dict(baseline_iterations=1, em_iterations=1, baseline_rollouts=None, em_rollouts=4, evaluation_rollouts=4,
            n_dists=2, n_rollouts=3)


def tiny_task():
    return Task(horizon=10)


@pytest.fixture(scope="module")
def tiny_study(tmp_path_factory):
    out = tmp_path_factory.mktemp("study")
    config = StudyConfig(seeds=(0,), variants=("GPS:MD", "EM-GPS:MD"), **TINY)
    return out, config, reproduce(out, config, task=tiny_task(), jobs=1)


def test_the_summary_has_the_documented_schema(tiny_study):
    out, config, summary = tiny_study
    assert not summary["failed_cells"]
    rows = summary["variants"]
    assert set(rows) == {"GPS:MD", "EM-GPS:MD", "exact-model optimum", "noise-blind LQR"}
    for name, row in rows.items():
        for key in ("success", "cost_median", "cost_q1", "cost_q3", "action_var", "final_distance_mean",
                    "learning_samples"):
            assert key in row, (name, key)
        assert set(row["success"]) == {"mean", "per_seed", "n_experiments", "ci95"}
        assert row["success"]["n_experiments"] == 6
        assert row["cost_q1"] <= row["cost_median"] <= row["cost_q3"]
    em = rows["EM-GPS:MD"]
    assert set(em["loglik"]["0"]) == {"0", "1"} and len(em["loglik"]["0"]["0"]) == 1
    assert set(em["theorem1"]["0"]) >= {"lhs", "rhs", "holds"}
    # EM-GPS's rollouts come on top of its baseline's
    assert rows["GPS:MD"]["learning_samples"] == 1 * 2 * 20  # iterations × conditions × GPS:MD's default
    assert em["learning_samples"] == rows["GPS:MD"]["learning_samples"] + 2 * 4
    for key in ("config", "task", "test_set", "versions", "git_revision", "seconds"):
        assert key in summary
    assert summary["versions"]["numpy"] == np.__version__
    report = (out / "report.md").read_text()
    assert "| EM-GPS:MD |" in report and "Theorem 1" in report
    for fig in ("cost_boxplots.png", "success.png", "sample_efficiency.png"):
        assert (out / fig).stat().st_size > 5_000


def test_aggregates_are_recomputed_from_the_cells(tiny_study):
    # the row's numbers follow from the cell's per-experiment data (an independent recomputation)
    out, config, summary = tiny_study
    cell = json.loads((cell_folder(out, "GPS:MD", 0) / "evaluation.json").read_text())
    ev = Evaluation.from_dict(cell["policy"])
    row = summary["variants"]["GPS:MD"]
    assert row["success"]["per_seed"] == [int(np.sum(cell["policy"]["success"]))]
    assert row["cost_median"] == pytest.approx(float(np.median(cell["policy"]["cost_to_go"])))
    assert row["final_distance_mean"] == pytest.approx(float(np.mean(ev.final_distance)))
    assert row["cost_median_per_seed"] == [pytest.approx(float(np.median(cell["policy"]["cost_to_go"])))]
    # the tested step's gains are the saved local controllers' (the point mass's test reads u_{K−1}: 0-based K−2)
    saved = load_controllers(cell_folder(out, "EM-GPS:MD", 0) / "controllers.npz")
    gains = summary["variants"]["EM-GPS:MD"]["tested_gain_per_seed"]["0"]
    for c, ctl in enumerate(saved):
        np.testing.assert_array_equal(gains[str(c)], ctl.F[tiny_task().horizon - 2])
    again = aggregate({"GPS:MD": {0: cell}}, {}, config.replace(variants=("GPS:MD",)))
    assert again["GPS:MD"]["cost_q3"] == pytest.approx(row["cost_q3"])


def test_a_row_with_fewer_seeds_than_asked_says_so_and_counts_the_attempts(tiny_study):
    from emgps_casadi.study.report import results_table

    out, config, _ = tiny_study
    cell = json.loads((cell_folder(out, "GPS:MD", 0) / "evaluation.json").read_text())
    asked = config.replace(variants=("GPS:MD", "GPS:PI"), seeds=(0, 1))
    rows = aggregate({"GPS:MD": {0: cell}}, {}, asked, attempts={"GPS:MD": {0: 2, 1: 2}, "GPS:PI": {0: 2, 1: 2}})
    assert rows["GPS:MD"]["seeds"] == [0] and rows["GPS:MD"]["seeds_asked"] == 2
    assert rows["GPS:MD"]["attempts"] == {"0": 2, "1": 2}
    assert rows["GPS:PI"]["failed"] and rows["GPS:PI"]["seeds"] == []
    table = results_table({"variants": rows})
    assert "| GPS:MD (**1 of 2 seeds**) (retried: seed 0, 1) |" in table
    assert "| GPS:PI | failed on every seed |" in table
    full = aggregate({"GPS:MD": {0: cell}}, {}, config.replace(variants=("GPS:MD",)))
    assert "seeds**" not in results_table({"variants": full}) and "retried" not in results_table({"variants": full})


def test_a_rerun_keeps_the_finished_cells_and_refuses_another_configuration(tiny_study):
    out, config, summary = tiny_study
    stamp = (cell_folder(out, "EM-GPS:MD", 0) / "evaluation.json").stat().st_mtime_ns
    again = reproduce(out, config, task=tiny_task(), jobs=1)
    assert (cell_folder(out, "EM-GPS:MD", 0) / "evaluation.json").stat().st_mtime_ns == stamp
    assert again["variants"]["EM-GPS:MD"]["cost_median"] == summary["variants"]["EM-GPS:MD"]["cost_median"]
    with pytest.raises(ValueError, match="config.em_iterations"):
        reproduce(out, config.replace(em_iterations=2), task=tiny_task(), jobs=1)


def test_the_same_seed_gives_the_same_summary(tmp_path):
    config = StudyConfig(seeds=(3,), variants=("GPS:MD",), **TINY)
    a = reproduce(tmp_path / "a", config, task=tiny_task(), jobs=1)["variants"]
    b = reproduce(tmp_path / "b", config, task=tiny_task(), jobs=1)["variants"]
    for rows in (a, b):
        for row in rows.values():
            row.pop("train_seconds", None)
    assert a == b


def test_config_checks():
    with pytest.raises(ValueError, match="starts from 'GPS:MD'"):
        StudyConfig(variants=("EM-GPS:MD",))
    with pytest.raises(ValueError, match="unknown study variant"):
        StudyConfig(variants=("GPS:XX",))
    with pytest.raises(ValueError, match="seeds"):
        StudyConfig(seeds=())
    with pytest.raises(ValueError, match="^tested_action_weight: must be a positive"):
        StudyConfig(tested_action_weight=0.0)


def test_the_tested_action_row_takes_the_study_weight(tiny_study, tmp_path):
    """The row *EM-GPS:MD/tested action* runs EM with the study's weight (each task's cost scale), the others without."""
    import shutil

    src, config, _ = tiny_study
    out = tmp_path / "study"
    shutil.copytree(src, out)
    config = config.replace(variants=config.variants + ("EM-GPS:MD/tested action",), tested_action_weight=7.5)
    with pytest.raises(ValueError, match="a different config.tested_action_weight"):  # cells ran at another
        reproduce(out, config, task=tiny_task(), jobs=1)
    config = config.replace(tested_action_weight=30.0)
    rows = reproduce(out, config, task=tiny_task(), jobs=1)["variants"]
    weights = {name: json.loads((cell_folder(out, name, 0) / "history.json").read_text())["settings"]["em"]
               ["tested_action_weight"] for name in ("EM-GPS:MD", "EM-GPS:MD/tested action")}
    assert weights == {"EM-GPS:MD": 0.0, "EM-GPS:MD/tested action": 30.0}
    assert rows["EM-GPS:MD/tested action"]["measures"].endswith("(w = 30)")


def test_emgps_from_a_saved_baseline_and_its_evaluation_by_the_cli(tiny_study, tmp_path, capsys):
    out, _, _ = tiny_study
    base = cell_folder(out, "GPS:MD", 0)
    task_file = tmp_path / "task.toml"
    task_file.write_text("horizon = 10\n")
    args = ["run", str(task_file), "--algorithm", "emgps-md", "--from", str(base), "--iterations", "1",
            "--rollouts", "4", "--out", str(tmp_path / "em"), "--quiet"]
    assert main(args) == 0
    assert "global policy" in capsys.readouterr().out
    hist = json.loads((tmp_path / "em" / "history.json").read_text())
    assert hist["algorithm"] == "emgps" and [p["iteration"] for p in hist["policy_records"]] == [1, 1]
    assert main(["run", str(task_file), "--algorithm", "emgps-pi", "--from", str(base), "--out",
                 str(tmp_path / "x"), "--quiet"]) == 2
    assert "holds a 'gps-md' run" in capsys.readouterr().err
    assert main(["evaluate", str(tmp_path / "em"), "--n-dists", "2", "--n-rollouts", "2"]) == 0
    res = json.loads((tmp_path / "em" / "evaluation.json").read_text())
    assert res["policy"]["n_experiments"] == 4 and set(res["reference"]) == {"oracle", "lqr"}
    assert main(["evaluate", str(tmp_path / "nothing")]) == 2
    assert "RUN_DIR" in capsys.readouterr().err


def test_the_reacher_quick_study_runs_on_its_held_out_targets(tmp_path):
    """The Reacher's quick study (``emgps reproduce --task models/reacher.toml --quick``'s settings), at K = 20
    to keep the suite short: the pipeline on the second task (SPEC §12)."""
    from pathlib import Path

    from emgps_casadi.config import load_task

    task = load_task(Path(__file__).resolve().parents[1] / "models" / "reacher.toml").replace(horizon=20)
    out = tmp_path / "reacher"
    summary = reproduce(out, StudyConfig.for_task(task, quick=True), task, jobs=1)  # no workers to start
    assert not summary["failed_cells"]
    rows = summary["variants"]
    assert set(rows) == {"GPS:MD", "EM-GPS:MD", "noise-aware iLQG", "noise-blind iLQR"}
    test_set = summary["test_set"]
    assert test_set["held_out"] and [c["target"] for c in test_set["conditions"]] == [
        [0.16, 0.04], [-0.02, 0.16], [0.10, -0.10]]
    assert rows["EM-GPS:MD"]["success"]["n_experiments"] == 3 * 3
    # the local controllers are judged on the two training targets, one per condition
    assert rows["EM-GPS:MD"]["local_controllers"]["n_experiments"] == 2 * 3
    # the noise-aware yardstick, re-planned for each held-out target, puts the fingertip on it
    assert rows["noise-aware iLQG"]["final_distance_mean"] < 0.01
    assert "held-out targets" in (out / "report.md").read_text()


def test_reproduce_takes_a_task_file():
    """``emgps reproduce --task``: the system's study settings (its quick one here), not the point mass's."""
    from pathlib import Path

    from emgps_casadi.config import load_task

    task = load_task(Path(__file__).resolve().parents[1] / "models" / "reacher.toml")
    quick = StudyConfig.for_task(task, quick=True)
    assert quick.variants == ("GPS:MD", "EM-GPS:MD") and quick.baseline_iterations == 1
    full = StudyConfig.for_task(task)
    assert full.variants[6:9] == ("EM-GPS:MD/tested action", "EM-GPS:MD/step input", "EM-GPS:MD/step input+tested action")
    assert full.variants[9:] == ("EM-GPS:PI/step input+tested action", "EM-GPS:iLQG/step input+tested action")
    assert full.em_iterations == 6 and full.seeds == (0, 1, 2) and full.tested_action_weight == 0.03
    point_mass = StudyConfig.for_task(Task())
    assert point_mass.seeds == tuple(range(10)) and point_mass.tested_action_weight == 30.0  # ten seeds, w = 30
    assert StudyConfig.for_task(Task(), quick=True) == StudyConfig.quick()
    with pytest.raises(SystemExit):
        main(["reproduce", "--task"])
