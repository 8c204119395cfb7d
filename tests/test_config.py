"""Task files: the shipped models load, bad keys and values give one-line errors naming the key."""

from pathlib import Path

import numpy as np
import pytest

from emgps_casadi.config import ConfigError, Task, load_task, task_from_dict, to_dict

MODELS = Path(__file__).resolve().parents[1] / "models"


def test_shipped_models():
    base = load_task(MODELS / "pointmass.toml")
    assert base == Task()  # the file and the dataclass defaults say the same thing
    paper = load_task(MODELS / "pointmass-paper.toml")
    np.testing.assert_array_equal(np.array(paper.cost.Qx), np.eye(4))
    accel = load_task(MODELS / "pointmass-accel.toml")
    assert accel.physics.actuation == "acceleration"
    assert base.horizon == 30 and base.noise.variance == 0.3 and len(base.conditions) == 2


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
