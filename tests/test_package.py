"""The public API: what ``import emgps_casadi`` provides, and the names the inference split keeps."""

import subprocess
import sys

import pytest

import emgps_casadi


def test_import_registers_the_env_without_casadi_or_torch():
    """In a fresh interpreter: ``gymnasium.make`` works after importing only the package, which stays light."""
    code = (
        "import sys, emgps_casadi, gymnasium\n"
        "env = gymnasium.make('emgps/PointMass-v0')\n"
        "assert isinstance(env.unwrapped, emgps_casadi.PointMass)\n"
        "heavy = [m for m in ('torch', 'casadi', 'sklearn') if m in sys.modules]\n"
        "assert not heavy, heavy\n"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr


def test_top_level_exports():
    from emgps_casadi.config import load_task
    from emgps_casadi.envs import PointMass

    assert emgps_casadi.PointMass is PointMass and emgps_casadi.load_task is load_task
    assert set(emgps_casadi.__all__) <= set(dir(emgps_casadi))


@pytest.mark.parametrize("module", ["emgps_casadi.inference", "emgps_casadi.inference.symbolic"])
def test_inference_names_survive_the_split(module):
    import importlib

    mod = importlib.import_module(module)
    names = ["SymbolicInference", "symbolic_inference", "symbolic_lgssm_loglik", "pack_model", "pack_moments",
             "pack_lgssm", "pack_sequences"]
    assert all(hasattr(mod, n) for n in names)
