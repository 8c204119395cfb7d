"""The resume rules both learning loops share (emgps_casadi.learning_loop.run_folder), and the GPS loop keeping them."""

import json
from dataclasses import dataclass

import pytest

from emgps_casadi import UsageError
from emgps_casadi.config import Task
from emgps_casadi.gps import GPSSettings, run_gps
from emgps_casadi.learning_loop.run_folder import check_conditions, check_files, resume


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
    # EM's settings are used as given: the point mass's own step guard does not override them
    recorded = json.loads((tmp_path / "whole" / "history.json").read_text())["settings"]["em"]
    assert recorded["revert_on_rise"] is False and recorded["rollouts_per_condition"] == 4
    np.testing.assert_array_equal(memory.controllers[0].F, folder.controllers[0].F)
    # a folder run stopped after one EM iteration, then resumed to two: iteration 0's pairs come from its files
    run_emgps(task, [ctl0, ctl0], settings, iterations=1, out_dir=tmp_path / "resumed")
    resumed = run_emgps(task, [ctl0, ctl0], settings, iterations=2, out_dir=tmp_path / "resumed")
    assert [p["learning_samples"] for p in resumed.policy_records] == [p["learning_samples"]
                                                                      for p in memory.policy_records]
    # the resumed EM refits its buffer from the saved rollouts (the GMM prior again): equal to rounding at first
    assert resumed.em_records[0].true_cost == memory.em_records[0].true_cost


@dataclass
class CountRecord:
    iteration: int
    condition: int
    value: int


class CountingStep:
    """A toy step: its controllers are counters, each iteration adds the iteration's first seed (a draw)."""

    record_type = CountRecord
    description = "count"
    fitters = None
    buffer_length = 0

    def __init__(self, fail_at=None):
        self.conditions, self.config, self.records = [0, 1], {"kind": "count"}, []
        self.controllers, self.fail_at = [0, 0], fail_at

    def resume_files(self, out, start):
        return [out / "counters.json"]

    def restore(self, out, saved, start):
        self.records = [CountRecord(**r) for r in saved["records"]]
        self.controllers = json.loads((out / "counters.json").read_text())

    def begin(self, seeds):
        self.records += [CountRecord(0, c, 0) for c in self.conditions]

    def iterate(self, i, seeds):
        from emgps_casadi.learning_loop import in_condition

        for j, c in enumerate(self.conditions):
            with in_condition(c):
                if i == self.fail_at and c == 1:
                    raise RuntimeError("the solver broke")
                self.controllers[j] += int(seeds[i, j, 0]) % 1000
            self.records.append(CountRecord(i + 1, c, self.controllers[j]))
        return {}

    def save(self, out, completed):
        (out / "counters.json").write_text(json.dumps(self.controllers))

    def history(self):
        return {}

    def finish(self, iterations, seeds):
        return False


def test_the_skeleton_names_the_failing_iteration_and_condition_and_resumes_to_the_same_records(tmp_path):
    from emgps_casadi.learning_loop import run_loop

    whole = run_loop(CountingStep(), 4, seed=7)
    with pytest.raises(RuntimeError, match=r"^at iteration 2, condition 1; .* holds the 2 completed iterations: "
                                           r"the solver broke$") as caught:
        run_loop(CountingStep(fail_at=2), 4, tmp_path, seed=7)
    assert type(caught.value.__cause__) is RuntimeError  # the original stays chained
    seen = []
    resumed = run_loop(CountingStep(), 4, tmp_path, seed=7, on_iteration=lambda i, ctls, trajs: seen.append(i))
    assert seen == [2, 3]  # only the iterations the folder did not hold
    assert [r.__dict__ for r in resumed] == [r.__dict__ for r in whole]
    assert json.loads((tmp_path / "history.json").read_text())["completed_iterations"] == 4
    (tmp_path / "counters.json").unlink()
    with pytest.raises(UsageError, match="counters.json: missing, though history.json records 4"):
        run_loop(CountingStep(), 4, tmp_path, seed=7)
    with pytest.raises(UsageError, match="^iterations: the output folder already holds 4 iterations"):
        run_loop(CountingStep(), 3, tmp_path, seed=7)


def test_a_later_stage_starts_only_from_a_finished_run_of_the_right_algorithm(tmp_path):
    from emgps_casadi.learning_loop.run_folder import finished_run

    with pytest.raises(UsageError, match=r"^--from: .* holds no finished baseline run \(history.json, controllers.npz\)"):
        finished_run(tmp_path, "--from", needs=("controllers.npz",), what="baseline run")
    (tmp_path / "controllers.npz").write_bytes(b"")
    write(tmp_path, algorithm="gps-md", iterations=3, completed_iterations=2, task={}, conditions=[0])
    with pytest.raises(UsageError, match="^--from: .* holds a 'gps-md' run; this needs a 'gps-pi' run"):
        finished_run(tmp_path, "--from", needs=("controllers.npz",), algorithm="gps-pi")
    with pytest.raises(UsageError, match="^--from: the run in .* stopped after 2 of 3 iterations; finish it first"):
        finished_run(tmp_path, "--from", algorithm="gps-md")
    write(tmp_path, algorithm="gps-md", iterations=3, completed_iterations=3, task={}, conditions=[0])
    assert finished_run(tmp_path, "--from", algorithm="gps-md")["conditions"] == [0]
    write(tmp_path, algorithm="gps-md", iterations=3, completed_iterations=3, conditions=[0])
    with pytest.raises(UsageError, match="history.json: missing key 'task'"):
        finished_run(tmp_path, "--from")
