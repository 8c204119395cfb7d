"""What every learning loop does with its output folder: the checks of a resume (SPEC §10 runs).

EM's loop and the GPS baselines write ``history.json`` (their configuration, the completed
iterations, the records) after every iteration and resume after the last completed one. The
rules are the same for both, so they live here once:

- the conditions are a non-empty list of distinct indices of the task's (a command's one
  ``condition`` an index of the task's);
- a damaged ``history.json`` (not JSON, not an object, a missing key, a record with a missing or
  unknown key) is one line naming the file and the key;
- a folder with another configuration is refused naming the first setting that differs, and one
  holding more iterations than asked for is refused under ``iterations:`` (the CLI names its flag);
- every file a resume needs must be there.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

from ..errors import UsageError
from ..files import check_same_run

HISTORY = "history.json"


def check_conditions(conditions: Sequence[int] | None, n_task: int) -> list[int]:
    """Return ``conditions`` (all of the task's when ``None``) as ints, checked: non-empty, distinct, in range."""
    conditions = list(range(n_task)) if conditions is None else list(conditions)
    valid = bool(conditions) and all(not isinstance(c, bool) and isinstance(c, (int, np.integer)) and 0 <= c < n_task
                                     for c in conditions)
    if not valid or len(set(map(int, conditions))) != len(conditions):
        raise UsageError(f"conditions: {conditions} is not a non-empty list of distinct indices below the task's {n_task}")
    return [int(c) for c in conditions]


def chosen_conditions(condition: int | None, n_task: int) -> list[int] | None:
    """Return ``[condition]`` (``None``, all of the task's, for ``None``), refusing an index the task lacks."""
    if condition is not None and not 0 <= condition < n_task:
        raise UsageError(f"condition: the task has {n_task} conditions (0 to {n_task - 1}), got {condition}")
    return None if condition is None else [condition]


def read_history(path: Path, required: Iterable[str], record_fields: set[str] | None = None,
                 record_required: set[str] | None = None, records_key: str | None = "records") -> dict:
    """Return the saved ``history.json``, checked (see the module docstring; ``records_key=None``: not its records)."""
    try:
        saved = json.loads(Path(path).read_text())
    except json.JSONDecodeError as err:
        raise UsageError(f"{path}: not valid JSON ({err}); choose another output folder") from None
    if not isinstance(saved, dict):
        raise UsageError(f"{path}: expected a JSON object, got {type(saved).__name__}")
    for key in ("completed_iterations", *([records_key] if records_key else []), *required):
        if key not in saved:
            raise UsageError(f"{path}: missing key {key!r} (a damaged file, or one written by an older version); "
                             "choose another output folder")
    done = saved["completed_iterations"]
    if isinstance(done, bool) or not isinstance(done, int) or done < 0:
        raise UsageError(f"{path}: completed_iterations: expected a non-negative integer, got {done!r}")
    if records_key is None:
        return saved
    if not isinstance(saved[records_key], list):
        raise UsageError(f"{path}: {records_key}: expected a list, got {type(saved[records_key]).__name__}")
    for n, r in enumerate(saved[records_key]):
        if not isinstance(r, dict):
            raise UsageError(f"{path}: {records_key}[{n}]: expected an object, got {type(r).__name__}")
        if record_fields is None:
            continue
        missing = sorted((record_required or set()) - set(r))
        unknown = sorted(set(r) - record_fields)
        if missing or unknown:
            what = f"missing key {missing[0]!r}" if missing else f"unknown key {unknown[0]!r}"
            raise UsageError(f"{path}: {records_key}[{n}]: {what}")
    return saved


def resume(out: Path, config: dict, iterations: int, **read) -> tuple[dict | None, int]:
    """Return ``(the saved history or None, the completed iterations)`` of ``out``, refusing what cannot resume.

    ``read`` goes to :func:`read_history` (its ``required`` keys, the record fields).
    """
    path = Path(out) / HISTORY
    if not path.exists():
        return None, 0
    saved = read_history(path, **read)
    check_same_run(saved, config)
    start = saved["completed_iterations"]
    if start > iterations:
        # keeping the later iterations would report a longer run than the one asked for
        raise UsageError(f"iterations: the output folder already holds {start} iterations, more than the "
                         f"{iterations} asked for; ask for at least {start} or choose another output folder")
    return saved, start


def check_files(paths: Iterable[Path], start: int) -> None:
    """Refuse a resume after ``start`` completed iterations when a file it needs is missing."""
    for path in paths:
        if not Path(path).is_file():
            raise UsageError(f"{path}: missing, though {HISTORY} records {start} completed iterations; "
                             "choose another output folder")


def rollout_file(out: Path, iteration: int, condition: int) -> Path:
    """The rollouts a loop fitted at ``iteration`` for ``condition`` (what a resume refits its buffer from)."""
    return Path(out) / f"rollouts_it{iteration:02d}_c{condition}.npz"


def buffered_rollout_files(out: Path, conditions: Sequence[int], start: int, buffer_length: int) -> list[Path]:
    """The rollout files of the dynamics buffers at ``start``: the last ``buffer_length`` iterations'."""
    return [rollout_file(out, i, c) for c in conditions for i in range(max(0, start - buffer_length), start)]


def refill_buffers(fitters, out: Path, conditions: Sequence[int], start: int, buffer_length: int) -> None:
    """Refit each condition's dynamics fitter on its saved rollouts of the buffered iterations, in order
    (the GMM prior is refitted: a resumed run equals an uninterrupted one to rounding)."""
    from ..rollouts import Trajectories

    for fitter, c in zip(fitters, conditions):
        for i in range(max(0, start - buffer_length), start):
            fitter.fit(Trajectories.load(rollout_file(out, i, c)))


def iteration_seeds(seed, iterations: int, n_conditions: int) -> np.ndarray:
    """Return ``[iterations + 1, n_conditions, 4]`` seeds from one run seed: every iteration, condition and
    use (evaluation, sampling, ...) its own, so a resumed run draws what the uninterrupted one did."""
    return np.random.SeedSequence(seed).generate_state(4 * (iterations + 1) * n_conditions).reshape(
        iterations + 1, n_conditions, 4)


def iterations_to_run(start: int, iterations: int, progress: bool, desc: str):
    """The iterations ``start .. iterations − 1``, behind a progress bar when ``progress``."""
    steps = range(start, iterations)
    if progress:
        from tqdm.auto import tqdm

        steps = tqdm(steps, desc=desc, initial=start, total=iterations)
    return steps


def finished_run(folder, flag: str, needs: Sequence[str] = (), algorithm: str | None = None,
                 what: str = "run") -> dict:
    """Return the ``history.json`` of the finished run in ``folder`` (what a later stage starts from).

    Refused under ``flag`` (the CLI's argument): a folder without ``history.json`` or one of
    ``needs``, a damaged history, a run of another ``algorithm``, a run stopped before its last iteration.
    """
    folder = Path(folder)
    files = (HISTORY, *needs)
    if not all((folder / name).is_file() for name in files):
        raise UsageError(f"{flag}: {folder} holds no finished {what} ({', '.join(files)})")
    saved = read_history(folder / HISTORY, required=("iterations", "task", "conditions"), records_key=None)
    if algorithm is not None and saved.get("algorithm") != algorithm:
        raise UsageError(f"{flag}: {folder} holds a {saved.get('algorithm')!r} run; this needs a {algorithm!r} run")
    if saved["completed_iterations"] != saved["iterations"]:
        raise UsageError(f"{flag}: the run in {folder} stopped after {saved['completed_iterations']} of "
                         f"{saved['iterations']} iterations; finish it first")
    return saved
