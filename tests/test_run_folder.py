"""The resume rules both learning loops share (emgps_casadi.run_folder), and the GPS loop keeping them."""

import json

import pytest

from emgps_casadi import UsageError
from emgps_casadi.config import Task
from emgps_casadi.gps import GPSSettings, run_gps
from emgps_casadi.run_folder import check_conditions, check_files, resume


@pytest.mark.parametrize("conditions", [[], [0, 0], [2], [-1], [True], [0.5]])
def test_conditions_must_be_distinct_indices_of_the_task(conditions):
    with pytest.raises(UsageError, match="conditions: .* is not a non-empty list of distinct indices below the task's 2"):
        check_conditions(conditions, 2)
    assert check_conditions(None, 2) == [0, 1] and check_conditions([1], 2) == [1]


def test_the_gps_loop_refuses_duplicate_conditions_before_any_work():
    with pytest.raises(UsageError, match="distinct indices"):
        run_gps(Task(horizon=5), GPSSettings(algorithm="gps-md"), iterations=1, conditions=[0, 0])


def write(folder, **history):
    (folder / "history.json").write_text(json.dumps(history))


def test_resume_refuses_another_configuration_more_iterations_and_damaged_files(tmp_path):
    assert resume(tmp_path, {"a": 1}, 3, required=("a",)) == (None, 0)
    write(tmp_path, a=1, completed_iterations=2, records=[{"x": 1}])
    saved, start = resume(tmp_path, {"a": 1}, 3, required=("a",), record_fields={"x"}, record_required={"x"})
    assert start == 2 and saved["records"] == [{"x": 1}]
    with pytest.raises(UsageError, match="holds a run with a different a"):
        resume(tmp_path, {"a": 2}, 3, required=("a",))
    with pytest.raises(UsageError, match="^iterations: the output folder already holds 2 iterations, more than the 1"):
        resume(tmp_path, {"a": 1}, 1, required=("a",))
    with pytest.raises(UsageError, match=r"records\[0\]: unknown key 'x'"):
        resume(tmp_path, {"a": 1}, 3, required=("a",), record_fields={"y"})
    write(tmp_path, a=1, completed_iterations=2)
    with pytest.raises(UsageError, match="missing key 'records'"):
        resume(tmp_path, {"a": 1}, 3, required=("a",))
    (tmp_path / "history.json").write_text("{not json")
    with pytest.raises(UsageError, match="not valid JSON"):
        resume(tmp_path, {"a": 1}, 3, required=("a",))


def test_a_missing_file_of_the_resume_is_named(tmp_path):
    (tmp_path / "controllers.npz").write_bytes(b"")
    check_files([tmp_path / "controllers.npz"], 2)
    with pytest.raises(UsageError, match=r"state.npz: missing, though history.json records 2 completed iterations"):
        check_files([tmp_path / "controllers.npz", tmp_path / "state.npz"], 2)


def test_emgps_in_memory_equals_emgps_from_its_folder_and_after_a_resume(tmp_path):
    """EM-GPS's guided step takes its pairs from the EM loop in memory; a folder run, resumed or not, gives the same."""
    import numpy as np

    from emgps_casadi.em import EMSettings
    from emgps_casadi.gps import EMGPSSettings, run_emgps
    from emgps_casadi.tasks import system_of

    task = Task(horizon=5)
    ctl0 = system_of(task).initial_controller("drift", 0.5)
    settings = EMGPSSettings(em=EMSettings(rollouts_per_condition=4, evaluation_rollouts=3), evaluation_rollouts=3)
    memory = run_emgps(task, [ctl0, ctl0], settings, iterations=2)
    folder = run_emgps(task, [ctl0, ctl0], settings, iterations=2, out_dir=tmp_path / "whole")
    assert [p["true_cost"] for p in memory.policy_records] == [p["true_cost"] for p in folder.policy_records]
    np.testing.assert_array_equal(memory.controllers[0].F, folder.controllers[0].F)
    # a folder run stopped after one EM iteration, then resumed to two: iteration 0's pairs come from its files
    run_emgps(task, [ctl0, ctl0], settings, iterations=1, out_dir=tmp_path / "resumed")
    resumed = run_emgps(task, [ctl0, ctl0], settings, iterations=2, out_dir=tmp_path / "resumed")
    assert [p["learning_samples"] for p in resumed.policy_records] == [p["learning_samples"]
                                                                      for p in memory.policy_records]
    # the resumed EM refits its buffer from the saved rollouts (the GMM prior again): equal to rounding at first
    assert resumed.em_records[0].true_cost == memory.em_records[0].true_cost
