"""The exception a user can fix, shared by every stage (the bottom of the import order), and the
checks of a plain argument that raise it, naming the argument."""

import math


class UsageError(ValueError):
    """Input the user can fix: a flag, a setting, a task file or an output folder.

    The message is one line that starts with what the user typed (``--iterations: must be at
    least 1, got 0``, ``temperature: must be a positive number``, ``results/em/history.json:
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


def check_positive(name: str, value) -> None:
    """Refuse the argument ``name`` unless it is a finite positive number (``None`` passes: a default is used)."""
    if value is not None and not (math.isfinite(value) and value > 0):
        raise UsageError(f"{name}: must be a positive number, got {value}")
