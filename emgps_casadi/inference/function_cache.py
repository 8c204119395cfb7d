"""Disk cache of casadi Functions (``casadi.Function.save/load``), keyed so stale files are never loaded.

A file's name carries the graph's name and a key: its shape and :func:`code_fingerprint`, a
hash of the code that defines the graph and of casadi's version. Any edit of that code, or
another casadi, gives new names, and the old files are simply not found.
"""

from __future__ import annotations

import hashlib
import logging
import time
from functools import lru_cache
from pathlib import Path
from typing import Callable

import casadi as ca

from ..files import atomic_path

log = logging.getLogger(__name__)


@lru_cache(maxsize=None)
def code_fingerprint(*files) -> str:
    """Return a short hash of the given source files (the graph-defining code) and casadi's version."""
    h = hashlib.sha1()
    for file in files:
        h.update(Path(file).read_bytes())
    h.update(ca.__version__.encode())
    return h.hexdigest()[:10]


def cache_path(cache_dir, name: str, key: str) -> Path:
    """Return the file that holds Function ``name`` under ``key`` (shape and code fingerprint) in ``cache_dir``."""
    return Path(cache_dir) / f"emgps_{name}_{key}.casadi"


def load_or_build(cache_dir, name: str, key: str, build: Callable[[], ca.Function]) -> tuple[ca.Function, str, float]:
    """Return ``(Function, source, seconds)``: loaded from ``cache_dir`` if there, else built (and saved).

    ``source`` is ``"loaded"`` or ``"built"``; ``cache_dir=None`` always builds and saves nothing.
    """
    t0 = time.perf_counter()
    path = None if cache_dir is None else cache_path(cache_dir, name, key)
    if path is not None and path.exists():
        f, source = ca.Function.load(str(path)), "loaded"
    else:
        f, source = build(), "built"
        if path is not None:
            path.parent.mkdir(parents=True, exist_ok=True)
            with atomic_path(path) as tmp:
                f.save(str(tmp))
    seconds = time.perf_counter() - t0
    log.debug("%s %s in %.3f s", source, name, seconds)
    return f, source, seconds
