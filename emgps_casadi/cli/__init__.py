"""The ``emgps`` command line (the console script ``emgps_casadi.cli:main``, and ``python -m emgps_casadi.cli``).

:mod:`.parser` declares the commands and their flags; each command (:mod:`.commands`) calls one
library entry point and prints the lines of its result; :func:`main` turns input the user can fix
into one line that names the flag the user typed.
"""

from __future__ import annotations

import re
import sys

from ..config import ConfigError
from ..errors import UsageError
from .parser import COMMANDS, EM_FLAGS, GPS_FLAGS, build_parser, task_file

__all__ = ["EM_FLAGS", "GPS_FLAGS", "build_parser", "main"]


def _is_user_error(err: BaseException) -> bool:
    """Whether ``err`` is input the user can fix: printed in one line rather than with a traceback.

    Every validation in the package raises :class:`~emgps_casadi.errors.UsageError`; any other
    ``ValueError`` (NumPy's ``LinAlgError``, a broadcast error) is a bug or a numerical failure.
    """
    return isinstance(err, UsageError)


def _flagged(err: BaseException, flags: dict) -> UsageError:
    """Return ``err`` as a UsageError that names the flag the user typed.

    A leading ``setting:`` becomes the flag; a resumed run's ``a different settings.cost_weight``
    gets the flag beside it.
    """
    message = str(err)
    name, sep, rest = message.partition(":")
    if sep and name in flags:
        return UsageError(f"{flags[name]}:{rest}")
    match = re.search(r"a different ([\w.]+);", message)
    if match:
        key = match.group(1)
        section, _, field = key.partition(".")
        flag = flags.get(key) or (flags.get(field) if section in ("settings", "dynamics") else flags.get(section))
        if flag:
            message = message.replace(f"a different {key};", f"a different {key} ({flag});", 1)
    return UsageError(message)


def main(argv=None) -> int:
    """Run the ``emgps`` command line; return its exit status.

    Input the user can fix (:func:`_is_user_error`: a :class:`~emgps_casadi.config.UsageError`,
    or a setting's ``ValueError``) is one line ``emgps COMMAND: error: MESSAGE`` on stderr and
    status 2, naming the flag the user typed; a controller that diverged is one line and status 1.
    Everything else (a bug, a singular matrix, a solver failure) keeps its traceback.
    """
    argv = sys.argv[1:] if argv is None else list(argv)
    # without a command (emgps --help, --version) no command's flags are declared: nothing heavy is imported
    parser = build_parser() if any(a in COMMANDS for a in argv) else build_parser(arguments=False)
    args = parser.parse_args(argv)

    def error(message, status):
        print(f"emgps {args.command}: error: {' '.join(str(message).split())}", file=sys.stderr)
        return status

    try:
        if hasattr(args, "task_flag"):  # TASK or --task (parser.task_file)
            args.task = task_file(args)
        return args.func(args)
    except FloatingPointError as err:
        # a run-time failure, not bad input: the controller produced a non-finite action
        return error(f"the controller diverged: {err}", 1)
    except ValueError as err:
        if not _is_user_error(err):
            raise
        # a task file's key (ConfigError) is no flag, even where it shares a flag's name (iterations)
        return error(err if args.flags is None or isinstance(err, ConfigError) else _flagged(err, args.flags), 2)
