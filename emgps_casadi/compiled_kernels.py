"""Per-step casadi kernels compiled to C with the system compiler, cached on disk (issue: compiled kernels).

Why. casadi evaluates an SX Function in its virtual machine, one instruction at a time; the
second-order kernels of the Newton Hessian (:mod:`.inference.filter_hessian`) spend most of their
time there. The same instructions as straight-line C, compiled once, run several times faster, and
without ``-ffast-math`` the compiler keeps every floating-point operation and its order, so the
results equal the interpreted ones (the tests compare them).

How. :func:`compiled` writes the Function's C (casadi's ``CodeGenerator``), compiles it into a
shared library with ``cc`` and loads it with ``casadi.external``. The library's name is a hash of
the Function's serialisation, casadi's version, the compiler and its flags, so a changed graph
or another casadi never loads a stale file. It lives in the kernel cache folder
(``EMGPS_KERNEL_CACHE``, else ``$XDG_CACHE_HOME/emgps_casadi/kernels``, else
``~/.cache/emgps_casadi/kernels``), written atomically and under a file lock, so concurrent
workers compile each kernel once. Only kernels whose shape does not depend on the horizon or the
number of rollouts are compiled (a mapped call over K·N reuses one library). A caller may load
what the cache holds at once and compile the rest only once it has been called often enough to
repay the compiler's time (:class:`~emgps_casadi.inference.filter_hessian.FilterHessian` does).

Fallback. With ``EMGPS_COMPILE=0`` (or ``off``), without a C compiler, or when a compilation
fails, the interpreted Function is used and :func:`kernel_report` says why; a run records that
report in its ``history.json``.
"""

from __future__ import annotations

import hashlib
import logging
import os
import shutil
import subprocess
import tempfile
import time
from contextlib import contextmanager
from pathlib import Path

import casadi as ca

from .files import atomic_path

log = logging.getLogger(__name__)

CFLAGS = ("-O1", "-fPIC", "-shared")
"""The compiler's flags. ``-O1`` against ``-O0``, measured side by side in one run on a 2-core
machine: the Newton Hessian's four kernels (point mass, K = 30) compile in 39 s instead of 14 s
(once per shape, then loaded from the cache), the Hessian takes 14.8 ms instead of 18.6 ms; no
flag that lets the compiler reorder floating-point arithmetic."""

_report: dict[str, str] = {}
"""Per kernel name: how it is evaluated (``compiled``, ``loaded``, or ``interpreted: <why>``)."""


def compile_mode() -> str:
    """Return ``"auto"`` (compile when a C compiler is found) or ``"off"``, from ``EMGPS_COMPILE``."""
    value = os.environ.get("EMGPS_COMPILE", "auto").strip().lower()
    if value in ("0", "off", "no", "false", "interpreted"):
        return "off"
    if value in ("", "1", "auto", "on", "yes", "true"):
        return "auto"
    from .errors import UsageError

    raise UsageError(f"EMGPS_COMPILE must be 'auto' or 'off' (or 1 / 0), got {value!r}")


def compiler() -> str | None:
    """Return the path of the C compiler (``CC``, else ``cc``, ``gcc``, ``clang``), ``None`` if there is none."""
    for name in filter(None, (os.environ.get("CC"), "cc", "gcc", "clang")):
        path = shutil.which(name)
        if path:
            return path
    return None


def cache_folder() -> Path:
    """Return the folder of the compiled kernels (see the module docstring)."""
    if os.environ.get("EMGPS_KERNEL_CACHE"):
        return Path(os.environ["EMGPS_KERNEL_CACHE"])
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "emgps_casadi" / "kernels"


def kernel_report() -> dict:
    """Return how this process evaluates its kernels: the mode, the compiler and each kernel's state."""
    return {"mode": compile_mode(), "compiler": compiler(), "cflags": " ".join(CFLAGS), "kernels": dict(_report)}


def _key(fn: ca.Function, cc: str) -> str:
    h = hashlib.sha1(fn.serialize().encode())
    h.update(f"{ca.__version__}|{cc}|{' '.join(CFLAGS)}".encode())
    return h.hexdigest()[:16]


@contextmanager
def _locked(path: Path):
    """Hold an exclusive lock on ``path`` (where ``fcntl`` exists): one process compiles, the others wait."""
    try:
        import fcntl
    except ImportError:  # not POSIX: concurrent compilations only cost time (the rename is atomic)
        yield
        return
    with open(path, "a") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield
        finally:
            path.unlink(missing_ok=True)  # a process still waiting holds the file open; later ones need none
            fcntl.flock(f, fcntl.LOCK_UN)


def _build(fn: ca.Function, cc: str, library: Path) -> None:
    """Write ``fn``'s C and compile it into ``library`` (atomically)."""
    name = fn.name()
    with tempfile.TemporaryDirectory(prefix="emgps_kernel_") as tmp:
        gen = ca.CodeGenerator(f"{name}.c", {"with_header": False})
        gen.add(fn)
        gen.generate(tmp + os.sep)
        with atomic_path(library) as partial:
            res = subprocess.run([cc, *CFLAGS, str(Path(tmp) / f"{name}.c"), "-o", str(partial)],
                                 capture_output=True, text=True)
            if res.returncode != 0:
                raise RuntimeError(f"{Path(cc).name} exited with {res.returncode}: {res.stderr.strip()[-500:]}")


def compiled(fn: ca.Function, build: bool = True) -> ca.Function:
    """Return ``fn`` evaluated by compiled C (same inputs, outputs and results), or ``fn`` itself.

    ``fn`` itself is returned, and :func:`kernel_report` says why, when compilation is off, no
    compiler is found or the compilation fails (its message is logged as a warning), and, with
    ``build=False``, when the library is not in the cache yet (it is loaded if it is).
    """
    name = fn.name()
    label = f"{name}({', '.join(str(fn.nnz_in(i)) for i in range(fn.n_in()))})"  # a name and its shape
    if compile_mode() == "off":
        _report[label] = "interpreted: EMGPS_COMPILE is off"
        return fn
    cc = compiler()
    if cc is None:
        _report[label] = "interpreted: no C compiler found (cc, gcc, clang; or set CC)"
        return fn
    folder = cache_folder()
    library = folder / f"emgps_{name}_{_key(fn, cc)}.so"
    try:
        folder.mkdir(parents=True, exist_ok=True)
        state = "loaded"
        if not library.exists() and not build:
            _report[label] = "interpreted: not compiled yet"
            return fn
        if not library.exists():
            with _locked(folder / f".{library.name}.lock"):
                if not library.exists():  # another process may have built it while this one waited
                    t0 = time.perf_counter()
                    _build(fn, cc, library)
                    state = "compiled"
                    log.info("compiled kernel %s in %.1f s into %s", name, time.perf_counter() - t0, library)
        out = ca.external(name, str(library))
    except (OSError, RuntimeError) as err:
        log.warning("kernel %s is interpreted: compiling it failed (%s)", name, err)
        _report[label] = f"interpreted: compilation failed ({err})"
        return fn
    _report[label] = state
    return out
