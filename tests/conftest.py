"""Fixtures shared by the test modules: the default task and its exact-model optimum (SPEC §10)."""

import os

import pytest

from emgps_casadi.config import Task
from emgps_casadi.evaluation.yardsticks import exact_model_optimum

try:
    from hypothesis import settings as hypothesis_settings
except ImportError:  # hypothesis is a test extra; without it only tests/test_properties.py cannot run
    hypothesis_settings = None

if hypothesis_settings is not None:
    # Property tests draw the same examples on every run, so a failure in a CI log replays
    # locally: the blob printed with it is passed to ``@reproduce_failure``. No example database
    # (derandomised runs do not use one). HYPOTHESIS_PROFILE=default restores random search.
    hypothesis_settings.register_profile("derandomized", derandomize=True, print_blob=True, database=None)
    hypothesis_settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "derandomized"))


@pytest.fixture(scope="session")
def task():
    return Task()


@pytest.fixture(scope="session")
def oracle(task):
    """The exact-model optimum from ``[0, 5]`` (one IPOPT solve, shared by every test that compares to it)."""
    return exact_model_optimum(task, 0)
