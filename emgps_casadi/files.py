"""Atomic file writing: a crash or a concurrent reader never sees a half-written file.

Everything is written to a temporary name beside the target and renamed onto it
(``os.replace`` is atomic on POSIX and Windows within one file system). An output folder is
created and checked writable before a run starts (:func:`output_folder`).
"""

from __future__ import annotations

import json
import os
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from .errors import UsageError


@contextmanager
def atomic_path(path):
    """Yield a temporary path beside ``path`` to write to; it replaces ``path`` when the block succeeds.

    The temporary name carries the process id, so concurrent writers of one target do not
    clobber each other's temporary file. On an exception the temporary file is removed and
    ``path`` is left as it was.
    """
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def write_json(path, data, indent: int = 2) -> None:
    """Write ``data`` as JSON to ``path`` atomically (a trailing newline included)."""
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(data, indent=indent) + "\n")


def save_npz(path, **arrays) -> None:
    """Write ``arrays`` to the ``.npz`` file ``path`` atomically (``np.savez``)."""
    with atomic_path(path) as tmp, open(tmp, "wb") as f:  # a file object: savez appends no ".npz"
        np.savez(f, **arrays)


def output_folder(path, name: str = "out") -> Path:
    """Return the folder ``path``, created and checked writable before any work is done (refused under ``name``)."""
    out = Path(path)
    if out.exists() and not out.is_dir():
        raise UsageError(f"{name}: {out} exists and is not a folder")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise UsageError(f"{name}: cannot create the folder {out} ({err.strerror or err})") from None
    if not os.access(out, os.W_OK | os.X_OK):
        raise UsageError(f"{name}: the folder {out} is not writable")
    return out


def check_same_run(saved: dict, config: dict, what: str = "run") -> None:
    """Refuse to resume a folder whose stored configuration differs from ``config``.

    Raises :class:`~emgps_casadi.errors.UsageError` naming the first differing key, down to the
    field of a settings dict (``settings.kl_step``), so the CLI can name the user's flag.
    """
    for key, value in config.items():
        if saved.get(key) != value:
            if isinstance(value, dict) and isinstance(saved.get(key), dict):
                differing = sorted(k for k in set(value) | set(saved[key]) if value.get(k) != saved[key].get(k))
                key = f"{key}.{differing[0]}"
            raise UsageError(f"the output folder holds a {what} with a different {key}; resume with the same "
                             "settings or choose another output folder")


VERSIONED_PACKAGES = ("emgps-casadi", "numpy", "scipy", "casadi", "torch", "scikit-learn", "pymunk", "gymnasium",
                      "mujoco", "matplotlib")
"""The packages whose versions every run stores beside its results."""


def package_versions() -> dict:
    """Return ``{package: version}`` of :data:`VERSIONED_PACKAGES` (``None`` for one not installed)."""
    from importlib import metadata

    out = {}
    for name in VERSIONED_PACKAGES:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = None
    return out


def git_revision() -> str | None:
    """Return the source tree's git revision (``None`` outside a git checkout): the stamp of every measured figure."""
    import subprocess

    try:
        res = subprocess.run(["git", "rev-parse", "HEAD"], cwd=Path(__file__).resolve().parent, capture_output=True,
                             text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return None
    return res.stdout.strip() or None if res.returncode == 0 else None
