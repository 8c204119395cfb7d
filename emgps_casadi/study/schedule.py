"""Run a graph of jobs on any ``concurrent.futures`` executor: dependencies, one retry, a report per job.

The executor is a process pool (the local default) or a Dask cluster's
``Client.get_executor()``; both hand back ``concurrent.futures.Future`` objects, so one scheduler
serves both. A job runs once every job it depends on has succeeded; a job whose dependency
failed is not run and says why; a failed job is retried once (a worker lost, a transient
solver error) before it is reported failed.
"""

from __future__ import annotations

from concurrent.futures import FIRST_COMPLETED, wait
from typing import Callable, Hashable, NamedTuple


class Outcome(NamedTuple):
    """What became of one job."""

    key: Hashable
    result: object
    error: str | None
    """The job's traceback (its last attempt's), or why it was not run; ``None`` on success."""
    attempts: int


def run_jobs(executor, fn: Callable, jobs: dict, depends: dict | None = None, retries: int = 1,
             report: Callable[[Outcome], None] | None = None) -> dict:
    """Return ``{key: Outcome}`` after running ``fn(*jobs[key])`` for every key.

    ``fn`` returns ``(result, error)``, ``error`` a traceback string or ``None``, so a failure
    inside a job never breaks the scheduler. ``depends[key]`` is the key it waits for (absent or
    ``None``: none); ``executor=None`` runs everything in this process, in dependency order.
    """
    depends = {} if depends is None else depends
    waiting: dict = {}
    for key in jobs:
        dep = depends.get(key)
        if dep is not None and dep in jobs:
            waiting.setdefault(dep, []).append(key)
    ready = [k for k in jobs if depends.get(k) is None or depends[k] not in jobs]
    outcomes: dict = {}
    attempts = {k: 0 for k in jobs}

    def finish(key, result, error):
        if error is not None and attempts[key] <= retries:
            return [key]  # once more
        outcomes[key] = Outcome(key, result, error, attempts[key])
        if report is not None:
            report(outcomes[key])
        follow = waiting.get(key, [])
        if error is None:
            return follow
        for k in follow:  # never run: everything below a failure says so
            cascade(k, f"not run: {key} failed")
        return []

    def cascade(key, why):
        attempts[key] = 0
        outcomes[key] = Outcome(key, None, why, 0)
        if report is not None:
            report(outcomes[key])
        for k in waiting.get(key, []):
            cascade(k, why)

    if executor is None:
        queue = list(ready)
        while queue:
            key = queue.pop(0)
            attempts[key] += 1
            result, error = fn(*jobs[key])
            queue = finish(key, result, error) + queue
        return outcomes
    pending = {}
    for key in ready:
        attempts[key] += 1
        pending[executor.submit(fn, *jobs[key])] = key
    while pending:
        complete, _ = wait(list(pending), return_when=FIRST_COMPLETED)
        for fut in complete:
            key = pending.pop(fut)
            try:
                result, error = fut.result()
            except Exception as err:  # the worker itself died or the task could not be sent
                result, error = None, f"{type(err).__name__}: {err}"
            for nxt in finish(key, result, error):
                attempts[nxt] += 1
                pending[executor.submit(fn, *jobs[nxt])] = nxt
    return outcomes
