"""The tests whose margins are near rounding level, rerun under each OpenBLAS kernel this CPU runs.

Each kernel rounds matrix products differently (blocking, FMA), so a margin tuned on one
machine can fail on another; ``OPENBLAS_CORETYPE`` selects the kernel of a fresh process.
"""

from __future__ import annotations

import os
import platform
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

NODE_IDS = (
    "tests/test_dynamics.py::test_singular_normal_equations_fall_back_to_minimum_norm_and_say_so",
    "tests/test_dynamics.py::test_nearly_collinear_regressors_are_ill_conditioned_not_singular",
    "tests/test_symbolic.py::test_measurement_update_is_accurate_when_the_measurement_is_precise",
    "tests/test_kl_lqr.py",
)

# OPENBLAS_CORETYPE -> (the CPU flag its kernels need, the architectures OpenBLAS may report).
KERNELS = {
    "Haswell": ("avx2", {"Haswell"}),
    "Sandybridge": ("avx", {"Sandybridge"}),
    # Builds without their own Zen kernels (the NumPy wheels') run Haswell's for it.
    "Zen": ("avx2", {"Zen", "Haswell"}),
    "SkylakeX": ("avx512f", {"SkylakeX"}),
}

# Runs in the child: the tests, then which kernel every OpenBLAS loaded by then reports.
CHILD = """
import sys
import pytest
code = pytest.main(["-q", "-p", "no:cacheprovider", *sys.argv[2:]])
from threadpoolctl import threadpool_info
found = {i["filepath"]: i.get("architecture") for i in threadpool_info() if i["internal_api"] == "openblas"}
print("openblas kernels:", found)
if not found or not set(found.values()) <= set(sys.argv[1].split(",")):
    print("OPENBLAS_CORETYPE did not take effect")
    sys.exit(99)
sys.exit(int(code))
"""


def cpu_flags() -> set[str] | None:
    """Return the CPU's feature flags from /proc/cpuinfo, or None where there is none to read."""
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return None
    return {f for line in text.splitlines() if line.startswith("flags") for f in line.split(":", 1)[1].split()}


def numpy_uses_openblas() -> bool:
    import numpy  # noqa: F401  (loads the BLAS that threadpoolctl then sees)
    import scipy.linalg  # noqa: F401
    from threadpoolctl import threadpool_info

    return any(i["internal_api"] == "openblas" for i in threadpool_info())


@pytest.mark.slow
@pytest.mark.parametrize("coretype", list(KERNELS))
def test_rounding_sensitive_tests_pass_under_each_openblas_kernel(coretype):
    flag, architectures = KERNELS[coretype]
    flags = cpu_flags()
    if platform.machine().lower() not in ("x86_64", "amd64") or flags is None:
        pytest.skip("OpenBLAS x86 kernels and /proc/cpuinfo are needed to pick a kernel")
    if flag not in flags:
        # OpenBLAS would load the kernel anyway and die on an illegal instruction.
        pytest.skip(f"this CPU lacks {flag}, which the {coretype} kernel needs")
    if not numpy_uses_openblas():
        pytest.skip("NumPy is not linked to OpenBLAS")
    env = dict(os.environ, OPENBLAS_CORETYPE=coretype)  # overrides any value set outside
    proc = subprocess.run(
        [sys.executable, "-c", CHILD, ",".join(sorted(architectures)), *NODE_IDS],
        cwd=ROOT, env=env, capture_output=True, text=True, timeout=600,
    )
    out = proc.stdout + proc.stderr
    assert proc.returncode != 99, f"OpenBLAS ignored OPENBLAS_CORETYPE={coretype}:\n{out}"
    assert proc.returncode == 0, f"under OPENBLAS_CORETYPE={coretype}:\n{out}"
    assert " passed" in out, out
