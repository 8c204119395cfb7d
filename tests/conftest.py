"""Fixtures shared by the test modules: the default task and its exact-model optimum (SPEC §10)."""

import pytest

from emgps_casadi.config import Task
from emgps_casadi.trajopt.reference import exact_model_optimum


@pytest.fixture(scope="session")
def task():
    return Task()


@pytest.fixture(scope="session")
def oracle(task):
    """The exact-model optimum from ``[0, 5]`` (one IPOPT solve, shared by every test that compares to it)."""
    return exact_model_optimum(task, 0)
