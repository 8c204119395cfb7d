"""The exception a user can fix, shared by every stage (the bottom of the import order)."""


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
