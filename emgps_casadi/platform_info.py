"""What a run was computed on: the processor and the BLAS that NumPy and SciPy call.

Why. A learned row of the study moves with the machine by about its spread over seeds, because
OpenBLAS picks its kernel for the processor at load time (``Haswell`` on one, ``SkylakeX`` or
``Zen`` on another) and the kernels sum in different orders; EM's drift start turns on such
rounding (README, the observation modes), and ``tests/test_blas_kernels.py`` reruns the tests whose
margins are near rounding level under each kernel. A figure is comparable with another only
beside the processor and the kernel it was computed with, so benchmarks and runs record them.
"""

from __future__ import annotations

import os
import platform
from pathlib import Path


def processor() -> str:
    """The processor's model name (``/proc/cpuinfo`` on Linux, else what :mod:`platform` knows), or ``"unknown"``."""
    cpuinfo = Path("/proc/cpuinfo")
    if cpuinfo.is_file():
        for line in cpuinfo.read_text(errors="replace").splitlines():
            key, sep, value = line.partition(":")
            if sep and key.strip() == "model name" and value.strip():
                return " ".join(value.split())
    return platform.processor() or "unknown"


def blas_libraries() -> list[dict]:
    """The BLAS libraries loaded in this process (after NumPy and SciPy's linear algebra are imported):
    per library its implementation, version, the kernel chosen for this processor and its threads."""
    import numpy  # noqa: F401  (loads the BLAS threadpoolctl then sees)
    import scipy.linalg  # noqa: F401
    from threadpoolctl import threadpool_info

    keys = ("internal_api", "version", "architecture", "num_threads")
    out = []
    for info in threadpool_info():
        if info.get("user_api") != "blas":
            continue
        # the package whose wheel ships the library (site-packages/numpy.libs/…: numpy)
        owner = next((part.removesuffix(".libs") for part in Path(info.get("filepath", "")).parts
                      if part.endswith(".libs")), None)
        out.append({"package": owner, **{k: info.get(k) for k in keys}})
    return out


def platform_summary() -> dict:
    """``{"processor", "cpus", "machine", "blas": [...]}`` for a results file."""
    return {"processor": processor(), "cpus": os.cpu_count(), "machine": platform.machine(), "blas": blas_libraries()}


def describe_blas(blas: list[dict]) -> str:
    """One phrase per library: ``numpy: OpenBLAS 0.3.30 (Haswell kernel, 2 threads)``."""
    names = {"openblas": "OpenBLAS", "mkl": "MKL", "blis": "BLIS", "accelerate": "Accelerate"}
    parts = []
    for b in blas:
        inside = ", ".join(p for p in (f"{b['architecture']} kernel" if b.get("architecture") else "",
                                       f"{b['num_threads']} threads" if b.get("num_threads") else "") if p)
        name = f"{names.get(b.get('internal_api'), b.get('internal_api'))} {b.get('version') or ''}".strip()
        name = f"{b['package']}: {name}" if b.get("package") else name
        parts.append(f"{name} ({inside})" if inside else name)
    return "; ".join(parts) if parts else "no BLAS found"
