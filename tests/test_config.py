"""Task files: the shipped models load, bad keys and values give one-line errors naming the key."""

from pathlib import Path

import numpy as np
import pytest

from emgps_casadi.config import ConfigError, Task, load_task, task_from_dict, to_dict

MODELS = Path(__file__).resolve().parents[1] / "models"
REACHER = "system = 'reacher'\n[[conditions]]\nmean = [0, 0, 0, 0]\ntarget = [0.1, 0.1]\n"


def test_shipped_models():
    base = load_task(MODELS / "pointmass.toml")
    assert base == Task()  # the file and the dataclass defaults say the same thing
    paper = load_task(MODELS / "pointmass-paper.toml")
    np.testing.assert_array_equal(np.array(paper.cost.Qx), np.eye(4))
    accel = load_task(MODELS / "pointmass-accel.toml")
    assert accel.physics.actuation == "acceleration"
    assert base.horizon == 30 and base.noise.variance == 0.3 and len(base.conditions) == 2


def test_the_reacher_task_file():
    task = load_task(MODELS / "reacher.toml")
    assert task.system == "reacher" and (task.nx, task.nu, task.horizon) == (4, 2, 50)
    assert task.physics is None and task.cost.hessian == "gauss-newton"
    assert [c.target for c in task.conditions] == [(0.12, 0.12), (0.05, -0.15)]
    assert len(task.test_conditions) == 3 and all(c.target is not None for c in task.test_conditions)
    assert task_from_dict(to_dict(task)) == task
    with pytest.raises(ConfigError, match="make_cost: the reacher task 'reacher' has no quadratic cost"):
        task.make_cost()


def test_round_trip():
    task = Task().replace(noise__variance=0.03, horizon=10)
    assert task_from_dict(to_dict(task)) == task
    assert task.noise.variance == 0.03 and task.horizon == 10


@pytest.mark.parametrize(
    "text, match",
    [
        ("horizon = 30\nhorizn = 3\n", r"^horizn: unknown key"),
        ("[noise]\nvariance = -0.1\n", r"^noise.variance: must be non-negative"),
        ("[noise]\nmode = 'sometimes'\n", r"^noise.mode: unknown value"),
        ("[cost]\nQx = [1.0, -1.0, 0.0, 0.0]\n", r"^cost.Qx: must be positive semidefinite"),
        ("[cost]\nQx = [[1,1,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]\n", r"^cost.Qx: must be symmetric"),
        ("[cost]\nQu = [1.0, 0.0]\n", r"^cost.Qu: must be positive definite"),
        ("[physics]\ndt = 'fast'\n", r"^physics.dt: expected a number"),
        ("[physics]\nactuation = 'force'\n", r"^physics.actuation: unknown value"),
        ("[physics]\nwals = true\n", r"^physics.wals: unknown key"),
        ("horizon = 0\n", r"^horizon: expected a positive integer"),
        ("[[conditions]]\nmean = [0, 5, 0]\n", r"^conditions\[0\].mean: expected 4 entries"),
        ("[[conditions]]\nmean = [0, 5, 0, 0]\ncov = [-1, 0, 0, 0]\n", r"^conditions\[0\].cov: must be positive semidefinite"),
        ("horizon = \n", r"not valid TOML"),
        ("system = 'cartpole'\n", r"^system: unknown system 'cartpole' \(known: .*reacher"),
        ("[[conditions]]\nmean = [0, 5, 0, 0]\ntarget = [1, 2]\n", r"^conditions\[0\].target: this system's conditions take no target"),
        (REACHER + "[physics]\ndt = 0.1\n", r"^physics: the reacher system's task file has no \[physics\] section"),
        ("system = 'reacher'\n[[conditions]]\nmean = [0, 0, 0, 0]\n", r"^conditions\[0\].target: missing"),
        ("system = 'reacher'\n", r"^conditions: missing"),
        (REACHER + "[cost]\nrho = 0.0\n", r"^cost.rho: must be positive"),
        (REACHER + "[cost]\nhessian = 'bfgs'\n", r"^cost.hessian: unknown value 'bfgs'"),
        (REACHER + "[cost]\nQx = [1, 1]\n", r"^cost.Qx: unknown key"),
        (REACHER + "[[test_conditions]]\nmean = [0, 0, 0, 0]\ntarget = [0.1]\n", r"^test_conditions\[0\].target: expected 2 entries"),
    ],
)
def test_errors_name_the_key(tmp_path, text, match):
    path = tmp_path / "task.toml"
    path.write_text(text)
    with pytest.raises(ConfigError, match=match) as info:
        load_task(path)
    assert "\n" not in str(info.value)


def test_missing_file(tmp_path):
    with pytest.raises(ConfigError, match="no such task file"):
        load_task(tmp_path / "nope.toml")


def test_initial_moments_of_a_condition(tmp_path):
    path = tmp_path / "task.toml"
    path.write_text("[[conditions]]\nmean = [1, 2, 3, 4]\ncov = [0.5, 0.25, 0, 0]\n")
    task = load_task(path)
    m1, P1 = task.initial_moments(0)
    np.testing.assert_array_equal(m1, [1.0, 2.0, 3.0, 4.0])
    np.testing.assert_array_equal(P1, np.diag([0.5, 0.25, 0.0, 0.0]))  # a diagonal in the file, a matrix here
    np.testing.assert_array_equal(task.condition_mean(0), m1)
    np.testing.assert_array_equal(task.condition_cov(0), P1)


@pytest.mark.parametrize("beta, ok", [(1.0, True), (1, True), (0.01, False)])
def test_cost_beta_is_only_the_papers_transform(tmp_path, beta, ok):
    """The one β is the dynamics fit's cost_scale; a task's cost.beta other than 1 is refused, not ignored."""
    path = tmp_path / "task.toml"
    path.write_text(f"[cost]\nbeta = {beta}\n")
    if ok:
        assert load_task(path) == Task() and "beta" not in to_dict(Task())["cost"]
    else:
        with pytest.raises(ConfigError, match=r"^cost.beta: .*DynamicsSettings.cost_scale"):
            load_task(path)
