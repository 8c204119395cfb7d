"""What a run records about its machine: the processor and the BLAS libraries NumPy and SciPy load."""

import numpy as np
import pytest

from emgps_casadi.bench import markdown
from emgps_casadi.platform_info import blas_libraries, describe_blas, platform_summary, processor


def test_the_blas_found_is_the_one_numpy_was_built_against():
    """threadpoolctl's view of the loaded libraries against NumPy's own build record."""
    build = np.show_config(mode="dicts")["Build Dependencies"]["blas"]
    found = [b for b in blas_libraries() if b["package"] == "numpy"]
    if "openblas" not in build["name"]:
        pytest.skip(f"NumPy is built against {build['name']}")
    assert len(found) == 1 and found[0]["internal_api"] == "openblas"
    assert found[0]["version"] == build["version"]
    assert isinstance(found[0]["architecture"], str) and found[0]["architecture"]  # the kernel picked at load


def test_a_summary_names_each_library_its_package_kernel_and_threads():
    blas = [{"package": "numpy", "internal_api": "openblas", "version": "0.3.30", "architecture": "Haswell",
             "num_threads": 2},
            {"package": None, "internal_api": "mkl", "version": "2025.1", "architecture": None, "num_threads": None}]
    assert describe_blas(blas) == "numpy: OpenBLAS 0.3.30 (Haswell kernel, 2 threads); MKL 2025.1"
    assert describe_blas([]) == "no BLAS found"


def test_the_bench_header_carries_the_processor_and_the_blas_and_reads_older_files():
    base = {"quick": True, "sections": {}, "scaling": [], "seconds": 1.0}
    old = {**base, "machine": {"cpus": 2, "machine": "x86_64", "python": "3.11", "versions": {"casadi": "3"}}}
    new = {**base, "machine": {"python": "3.11", **platform_summary(), "versions": {"casadi": "3"}}}
    assert markdown(old).splitlines()[0].startswith("Measured by `emgps bench` (quick mode) on 2 CPUs, x86_64,")
    head = markdown(new).splitlines()[0]
    assert f"CPUs ({processor()})" in head and "BLAS " in head and describe_blas(new["machine"]["blas"]) in head
