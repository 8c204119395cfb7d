"""The exception a user can fix, shared by every stage (the bottom of the import order)."""


class UsageError(ValueError):
    """Input the user can fix: a flag, a setting, a task file or an output folder.

    The message is one line that starts with what the user typed (``--iterations: must be at
    least 1, got 0``, ``temperature: must be a positive number``, ``results/em/history.json:
    missing key 'records'``); the ``emgps`` command prints it without a traceback. Errors that
    signal a bug or a numerical failure are never of this type.
    """
