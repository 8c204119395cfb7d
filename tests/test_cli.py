"""End-to-end: the `emgps` console script."""

import json
import os
import shutil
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


def test_rollout_aims_each_condition_at_its_own_target(tmp_path):
    """The Reacher's two training targets are 0.28 m apart: one controller for both would miss each by half."""
    out = tmp_path / "reacher"
    assert main(["rollout", str(ROOT / "models/reacher.toml"), "--controller", "drift", "--n", "3", "--variance",
                 "1e-4", "--out", str(out)]) == 0
    assert json.loads((out / "summary.json").read_text())["median_final_distance"] < 0.03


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


def test_the_command_runs_as_a_module():
    res = subprocess.run([sys.executable, "-m", "emgps_casadi.cli", "--help"], capture_output=True, text=True)
    assert res.returncode == 0 and "usage: emgps" in res.stdout


@pytest.mark.parametrize("command", ["rollout", "em", "run", "evaluate", "reproduce", "study", "bench"])
def test_help(command, capsys):
    with pytest.raises(SystemExit) as done:
        main([command, "--help"])
    assert done.value.code == 0 and capsys.readouterr().out.startswith(f"usage: emgps {command}")


# -- bad input gets one clear line ---------------------------------------------------------------


def short_task(tmp_path):
    path = tmp_path / "short.toml"
    path.write_text("horizon = 10\n")
    return path


def em_args(task, out, *extra, iterations="1"):
    return ["em", str(task), "--iterations", iterations, "--rollouts", "4", "--eval-rollouts", "4",
            "--condition", "0", "--out", str(out), "--quiet", *extra]


def one_line_error(capsys, command="em"):
    err = capsys.readouterr().err
    assert "Traceback" not in err and err.count("\n") == 1 and err.startswith(f"emgps {command}: error: "), err
    return err


@pytest.mark.parametrize("flag, value, message", [
    ("--iterations", "-1", "--iterations: must be at least 1, got -1"),
    ("--iterations", "0", "--iterations: must be at least 1, got 0"),
    ("--rollouts", "0", "--rollouts: must be at least 1, got 0"),
    ("--eval-rollouts", "1", "--eval-rollouts: must be at least 2, got 1"),
    ("--variance", "-1", "--variance: must be a positive number, got -1"),
    ("--cost-weight", "0", "--cost-weight: must be a positive number, got 0"),
    ("--newton-steps", "0", "--newton-steps: must be an integer >= 1, got 0"),
    ("--condition", "2", "--condition: the task has 2 conditions (0 to 1), got 2"),
])
def test_em_refuses_an_impossible_flag_by_its_name(tmp_path, capsys, flag, value, message):
    out = tmp_path / "em"
    assert main(em_args(short_task(tmp_path), out, flag, value)) == 2
    assert message in one_line_error(capsys)
    assert not out.exists()  # refused before any work


def test_em_refuses_an_out_that_is_a_file(tmp_path, capsys):
    (tmp_path / "file").write_text("")
    assert main(em_args(short_task(tmp_path), tmp_path / "file")) == 2
    assert f"--out: {tmp_path / 'file'} exists and is not a folder" in one_line_error(capsys)


@pytest.mark.skipif(not hasattr(os, "geteuid") or os.geteuid() == 0, reason="root can write anywhere")
def test_em_refuses_an_out_it_cannot_create(tmp_path, capsys):
    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(0o555)
    try:
        assert main(em_args(short_task(tmp_path), locked / "em")) == 2
    finally:
        locked.chmod(0o755)
    assert f"--out: cannot create the folder {locked / 'em'}" in one_line_error(capsys)


def test_em_refuses_an_out_it_cannot_write(tmp_path, capsys, monkeypatch):
    # as root can write anywhere, the folder's permission is what os.access reports
    out = tmp_path / "em"
    out.mkdir()
    monkeypatch.setattr(os, "access", lambda path, mode: Path(path) != out)
    assert main(em_args(short_task(tmp_path), out)) == 2
    assert f"--out: the folder {out} is not writable" in one_line_error(capsys)


@pytest.fixture(scope="module")
def em_run(tmp_path_factory):
    """A finished two-iteration ``emgps em`` run on the short task: ``(task file, its folder)``."""
    root = tmp_path_factory.mktemp("em_run")
    task = short_task(root)
    assert main(em_args(task, root / "em", iterations="2")) == 0
    return task, root / "em"


def copy_run(em_run, tmp_path):
    task, out = em_run
    shutil.copytree(out, tmp_path / "em")
    return task, tmp_path / "em"


@pytest.mark.parametrize("change, named", [
    (["--condition", "1"], "a different conditions (--condition);"),
    (["--cost-weight", "0.1"], "a different settings.cost_weight (--cost-weight);"),
    (["--variance", "0.4"], "a different initial_controllers (--start, --variance);"),
    (["--start", "lqr"], "a different initial_controllers (--start, --variance);"),
    (["--dynamics", "naive"], "a different dynamics.method (--dynamics);"),
    (["--fit-actions", "planned"], "a different dynamics.fit_actions (--fit-actions);"),  # the point mass's: applied
    (["--clamp-to-action-bounds"], "a different settings.clamp_to_action_bounds (--clamp-to-action-bounds);"),
    (["--seed", "1"], "a different settings.seed (--seed);"),
])
def test_em_refuses_to_resume_with_other_settings(em_run, tmp_path, capsys, change, named):
    task, out = copy_run(em_run, tmp_path)
    args = em_args(task, out, iterations="3")
    if change[0] == "--condition":
        args[args.index("--condition") + 1] = change[1]
    else:
        args += change
    before = (out / "history.json").read_text()
    assert main(args) == 2
    err = one_line_error(capsys)
    assert f"the output folder holds a run with {named} resume with the same settings or choose another" in err
    assert (out / "history.json").read_text() == before


def test_em_refuses_to_resume_with_another_task(em_run, tmp_path, capsys):
    _, out = copy_run(em_run, tmp_path)
    other = tmp_path / "other.toml"
    other.write_text("horizon = 10\n[noise]\nvariance = 0.2\n")
    assert main(em_args(other, out, iterations="3")) == 2
    assert "a different task.noise (TASK);" in one_line_error(capsys)


def test_em_refuses_fewer_iterations_than_the_folder_holds(em_run, tmp_path, capsys):
    task, out = copy_run(em_run, tmp_path)
    assert main(em_args(task, out, iterations="1")) == 2
    assert ("--iterations: the output folder already holds 2 iterations, more than the 1 asked for"
            in one_line_error(capsys))


def test_em_history_stores_the_configuration(em_run):
    from emgps_casadi.config import load_task, to_dict

    task, out = em_run
    hist = json.loads((out / "history.json").read_text())
    assert hist["conditions"] == [0] and hist["task"] == to_dict(load_task(task))
    assert hist["settings"]["rollouts_per_condition"] == 4 and hist["dynamics"]["method"] == "latent-ipopt"
    assert len(hist["initial_controllers"]) == 16 and hist["iterations"] == hist["completed_iterations"] == 2


@pytest.mark.parametrize("damage, named", [
    (lambda h: h.pop("records"), "missing key 'records'"),
    (lambda h: h.pop("conditions"), "missing key 'conditions'"),
    (lambda h: h.pop("completed_iterations"), "missing key 'completed_iterations'"),
    (lambda h: h["records"][1].pop("true_cost"), "records[1]: missing key 'true_cost'"),
    (None, "not valid JSON"),
])
def test_em_damaged_history_is_one_line_naming_the_file_and_key(em_run, tmp_path, capsys, damage, named):
    task, out = copy_run(em_run, tmp_path)
    path = out / "history.json"
    if damage is None:
        path.write_text(path.read_text()[:-20])
    else:
        hist = json.loads(path.read_text())
        damage(hist)
        path.write_text(json.dumps(hist))
    assert main(em_args(task, out, iterations="3")) == 2
    assert f"{path}: {named}" in one_line_error(capsys)


@pytest.mark.filterwarnings("ignore:overflow encountered:RuntimeWarning")
def test_em_diverging_controller_is_one_line_with_status_1(tmp_path, capsys, monkeypatch):
    from emgps_casadi.em import EMTrajectoryOptimizer

    fit = EMTrajectoryOptimizer.fit

    def diverging(self, *args, **kwargs):
        new, hist = fit(self, *args, **kwargs)
        return new.with_params(F=np.full_like(new.F, 1e308)), hist  # finite gains, non-finite actions

    monkeypatch.setattr(EMTrajectoryOptimizer, "fit", diverging)
    out = tmp_path / "em"
    assert main(em_args(short_task(tmp_path), out)) == 1
    err = one_line_error(capsys)
    assert "the controller diverged: policy returned a non-finite action at step 0 (condition 0) at iteration 1" in err
    assert f"{out} holds the 1 completed iterations" in err
    assert json.loads((out / "history.json").read_text())["completed_iterations"] == 1


def test_internal_errors_keep_their_traceback(tmp_path, monkeypatch):
    import emgps_casadi.envs as envs
    from emgps_casadi.cli import _is_user_error
    from emgps_casadi.gps import GPSSettings

    task = short_task(tmp_path)

    def singular(task, variance):
        raise np.linalg.LinAlgError("Singular matrix")

    monkeypatch.setattr(envs, "drift_controller", singular)
    with pytest.raises(np.linalg.LinAlgError):
        main(em_args(task, tmp_path / "a"))

    def broadcast(task, variance):  # a shape bug inside the package's own arithmetic
        return task.make_cost().value(np.zeros((2, 3, 4)), np.zeros((5, 2)))

    monkeypatch.setattr(envs, "drift_controller", broadcast)
    with pytest.raises(ValueError, match="broadcast"):
        main(em_args(task, tmp_path / "b"))

    def missing(task, variance):
        return {}["F"]

    monkeypatch.setattr(envs, "drift_controller", missing)
    with pytest.raises(KeyError):
        main(em_args(task, tmp_path / "c"))

    # a setting's own check (a plain ValueError raised by the package) is the user's
    with pytest.raises(ValueError) as caught:
        GPSSettings(rollouts_per_condition=1)
    assert _is_user_error(caught.value)


@pytest.mark.parametrize("flag, value, message", [
    ("--rollouts", "1", "--rollouts: must be at least 2, got 1"),
    ("--eval-rollouts", "1", "--eval-rollouts: must be at least 2, got 1"),
    ("--variance", "0", "--variance: must be a positive number, got 0"),
    ("--variance", "-1", "--variance: must be a positive number, got -1"),
])
def test_run_refuses_an_impossible_flag_by_its_name(tmp_path, capsys, flag, value, message):
    out = tmp_path / "gps"
    args = ["run", str(short_task(tmp_path)), "--algorithm", "gps-md", "--iterations", "1", "--condition", "0",
            "--out", str(out), "--quiet", flag, value]
    assert main(args) == 2
    assert message in one_line_error(capsys, "run")
    assert not out.exists()


def test_a_killed_em_run_resumes_to_the_uninterrupted_result(tmp_path):
    """A real SIGKILL midway through ``emgps em``; the resumed run equals the uninterrupted one."""
    import signal
    import subprocess
    import sys
    import time

    from emgps_casadi.controllers import load_controllers

    task = short_task(tmp_path)  # K = 10: three iterations leave seconds between the first and the last
    base = [sys.executable, "-m", "emgps_casadi.cli", "em", str(task), "--iterations", "3", "--condition", "0",
            "--rollouts", "5", "--eval-rollouts", "4", "--newton-steps", "2", "--quiet"]
    full, killed = tmp_path / "full", tmp_path / "killed"
    subprocess.run(base + ["--out", str(full)], check=True, capture_output=True)
    proc = subprocess.Popen(base + ["--out", str(killed)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    hist = killed / "history.json"
    deadline = time.monotonic() + 300
    while not (hist.exists() and json.loads(hist.read_text())["completed_iterations"] >= 1):
        assert proc.poll() is None and time.monotonic() < deadline, "the run ended before it could be killed"
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    done = json.loads(hist.read_text())["completed_iterations"]  # written atomically: always whole
    assert 1 <= done < 3
    subprocess.run(base + ["--out", str(killed)], check=True, capture_output=True)
    a, b = (json.loads((d / "history.json").read_text()) for d in (full, killed))
    assert b["completed_iterations"] == 3
    # equal to rounding: the resumed fitter's warm start is refitted from the saved rollouts, which
    # IPOPT reproduces to its tolerance, not bit for bit (measured: 4e-14 relative in the costs at K = 30,
    # 1.1e-9 at K = 10; a resume that refitted nothing, or the wrong rollouts, differs by whole per cent)
    np.testing.assert_allclose([r["true_cost"] for r in b["records"]], [r["true_cost"] for r in a["records"]],
                               rtol=1e-7)
    for ca_, cb in zip(load_controllers(full / "controllers.npz"), load_controllers(killed / "controllers.npz")):
        np.testing.assert_allclose(cb.F, ca_.F, rtol=1e-7, atol=1e-9)
        np.testing.assert_allclose(cb.e, ca_.e, rtol=1e-7, atol=1e-9)


def test_every_flag_of_a_setting_leaves_its_default_to_the_settings_class():
    """A default lives in one place: the flags of settings fields default to None and their help prints the class's."""
    from emgps_casadi.cli import EM_FLAGS, GPS_FLAGS, build_parser
    from emgps_casadi.em import EMSettings

    sub = next(a for a in build_parser()._actions if a.dest == "command").choices
    for command, flags in (("em", EM_FLAGS), ("run", GPS_FLAGS)):
        for action in sub[command]._actions:
            if action.option_strings and any(f in flags.values() for f in action.option_strings):
                assert action.default is None, (command, action.option_strings, action.default)
    helps = {a.option_strings[0]: a.help for a in sub["em"]._actions if a.option_strings}
    assert f"(default: {EMSettings().evaluation_rollouts})" in helps["--eval-rollouts"]
    assert f"{EMSettings.paper().cost_weight} with paper" in helps["--cost-weight"]


def test_field_docs_read_the_string_under_each_field():
    from dataclasses import dataclass

    from emgps_casadi.field_docs import field_docs, field_help

    @dataclass
    class Example:
        rate: float = 0.5
        """Step size, e.g. 0.5 for ``sgd``. Later sentences are not help."""
        plain: int = 3
        none: str | None = None
        """Left to :data:`SOMEWHERE`."""

    assert field_docs(Example) == {"rate": "Step size, e.g. 0.5 for ``sgd``. Later sentences are not help.",
                                   "none": "Left to :data:`SOMEWHERE`."}
    assert field_help(Example, "rate") == "Step size, e.g. 0.5 for sgd (default: 0.5)"
    assert field_help(Example, "none") == "Left to SOMEWHERE"
    assert field_help(Example, "plain", default="the task's") == "plain (default: the task's)"


def test_the_command_list_imports_no_stage_of_the_pipeline():
    """``emgps --help`` declares no command's flags, so it imports neither casadi, torch nor scikit-learn."""
    code = ("import sys\nfrom emgps_casadi.cli import main\n"
            "try:\n    main(['--help'])\nexcept SystemExit as done:\n    assert done.code == 0\n"
            "heavy = [m for m in ('torch', 'casadi', 'sklearn') if m in sys.modules]\nassert not heavy, heavy\n")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert "usage: emgps" in done.stdout and "evaluate" in done.stdout


def test_a_task_file_key_is_not_named_as_a_flag(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text("iterations = 0\n")  # the task file's key, not --iterations
    assert main(em_args(bad, tmp_path / "em")) == 2
    assert "error: iterations: expected a positive integer, got 0" in one_line_error(capsys)


def test_the_entry_points_name_their_own_arguments(tmp_path):
    """The library's entry points take plain arguments and refuse them by name, before any work."""
    from emgps_casadi import UsageError
    from emgps_casadi.em.run_task import run_em_task
    from emgps_casadi.gps.run_task import run_gps_task

    task = short_task(tmp_path)
    with pytest.raises(UsageError, match=r"^rollouts_per_condition: must be at least 1, got 0"):
        run_em_task(task, tmp_path / "em", settings={"rollouts_per_condition": 0})
    with pytest.raises(UsageError, match=r"^condition: the task has 2 conditions \(0 to 1\), got 2"):
        run_em_task(task, tmp_path / "em", condition=2)
    with pytest.raises(UsageError, match=r"^newton_steps: must be an integer >= 1"):
        run_em_task(task, tmp_path / "em", settings={"newton_steps": 0})
    with pytest.raises(UsageError, match=r"^from_dir: only the EM-GPS variants"):
        run_gps_task(task, tmp_path / "gps", "gps-md", from_dir=tmp_path)
    with pytest.raises(UsageError, match=r"^initial_variance: must be a positive number"):
        run_gps_task(task, tmp_path / "gps", "emgps-md", settings={"initial_variance": 0.0})
    assert not (tmp_path / "em").exists() and not (tmp_path / "gps").exists()


def test_every_command_takes_its_task_as_task_or_with_the_task_flag(tmp_path, capsys):
    """``emgps em models/reacher.toml`` and ``emgps em --task models/reacher.toml`` are the same command."""
    task = str(ROOT / "models/pointmass.toml")
    for how, args in (("positional", [task]), ("flag", ["--task", task])):
        out = tmp_path / how
        assert main(["rollout", *args, "--controller", "lqr", "--n", "2", "--out", str(out)]) == 0
    assert np.array_equal(np.load(tmp_path / "positional" / "rollouts.npz")["states"],
                          np.load(tmp_path / "flag" / "rollouts.npz")["states"])
    capsys.readouterr()
    assert main(["em", "--out", str(tmp_path / "none")]) == 2
    assert "error: TASK: the task file is missing" in one_line_error(capsys)
    assert main(["em", task, "--task", str(ROOT / "models/reacher.toml"), "--out", str(tmp_path / "two")]) == 2
    assert "error: TASK: given twice" in one_line_error(capsys)
    assert not (tmp_path / "none").exists() and not (tmp_path / "two").exists()
