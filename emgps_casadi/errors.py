"""The exception a user can fix, shared by every stage (the bottom of the import order), and the
checks of a plain argument (a number, an array of numbers) that raise it, naming the argument."""

import numbers
import reprlib

import numpy as np


class UsageError(ValueError):
    """Input the user can fix: a flag, a setting, a task file or an output folder.

    The message is one line that starts with what the user typed (``--iterations: must be at
    least 1, got 0``, ``cost_weight: must be a positive number``, ``results/em/history.json:
    missing key 'records'``); the ``emgps`` command prints it without a traceback. Errors that
    signal a bug or a numerical failure are never of this type.
    """


class NumericalError(ArithmeticError):
    """A computation that failed numerically: a computed covariance that lost definiteness, a
    non-finite improvement. The message starts with where it happened (``PI²: cov[3] is not
    positive definite``); the ``emgps`` command keeps its traceback, as for a bug, since no flag
    the user typed can fix it."""


def check_at_least(name: str, value, low) -> None:
    """Refuse the argument ``name`` below ``low`` (``None`` passes: a default is used)."""
    if value is not None and value < low:
        raise UsageError(f"{name}: must be at least {low}, got {value}")


def _is_real(value) -> bool:
    # bool is an int subclass, but True is never meant as a number here
    return isinstance(value, numbers.Real) and not isinstance(value, (bool, np.bool_))


def check_positive(name: str, value, *, allow_none: bool = False, error: type[Exception] = UsageError):
    """Refuse the argument ``name`` unless it is a finite positive number; return it.

    ``None`` is refused unless ``allow_none`` (an optional argument whose default is used); bools and
    non-numbers are refused.
    ``error`` is the exception raised.
    """
    if value is None and allow_none:
        return value
    if not (_is_real(value) and np.isfinite(value) and value > 0):
        raise error(f"{name}: must be a positive number, got {value!r}")
    return value


def check_nonnegative(name: str, value, *, allow_none: bool = False, error: type[Exception] = UsageError):
    """Refuse the argument ``name`` unless it is a finite number ``>= 0``; return it.

    ``None`` is refused unless ``allow_none`` (an optional argument whose default is used); bools and
    non-numbers are refused.
    ``error`` is the exception raised.
    """
    if value is None and allow_none:
        return value
    if not (_is_real(value) and np.isfinite(value) and value >= 0):
        raise error(f"{name}: must be a non-negative number, got {value!r}")
    return value


def _shape_text(shape) -> str:
    dims = ["*" if d is None else str(d) for d in shape]
    return f"({dims[0]},)" if len(dims) == 1 else f"({', '.join(dims)})"


def finite_array(name: str, value, shape=None, ndim: int | None = None, dtype=float, *,
                 error: type[Exception] = UsageError) -> np.ndarray:
    """Return ``np.asarray(value, dtype=dtype)`` after checking it is a finite array.

    Refused, with ``error`` naming ``name``: a value that does not convert, a number of
    dimensions other than ``ndim``, a shape other than ``shape`` (an entry ``None`` takes any
    length) and any NaN or infinite entry (the message gives the first one's index).
    """
    try:
        arr = np.asarray(value, dtype=dtype)
    except (TypeError, ValueError):
        raise error(f"{name}: expected an array of numbers, got {reprlib.repr(value)}") from None
    if ndim is not None and arr.ndim != ndim:
        raise error(f"{name}: must have {ndim} dimension{'s' if ndim != 1 else ''}, got shape {arr.shape}")
    if shape is not None:
        shape = tuple(shape)
        if arr.ndim != len(shape) or any(d is not None and d != n for d, n in zip(shape, arr.shape)):
            raise error(f"{name}: must have shape {_shape_text(shape)}, got {arr.shape}")
    try:
        bad = ~np.isfinite(arr)
    except TypeError:  # strings, objects: no finiteness to speak of
        raise error(f"{name}: expected an array of numbers, got dtype {arr.dtype}") from None
    if bad.any():
        if arr.ndim == 0:
            raise error(f"{name}: must be finite, got {arr.item()!r}")
        first = tuple(int(i) for i in np.argwhere(bad)[0])
        where = first[0] if arr.ndim == 1 else first
        raise error(f"{name}: must be finite, got NaN or infinite values (first at index {where})")
    return arr
