"""One skeleton for every learning loop: EM's and the three GPS baselines' (SPEC §5–10).

A loop runs ``iterations`` times over its conditions: sample, fit, update, evaluate. What is the
same for every algorithm lives here once — checking the arguments, resuming from the output
folder and its refusals (:mod:`.run_folder`), the seeds, the dynamics buffers, the yardsticks,
the progress bar, saving the rollouts and ``history.json`` atomically after every iteration,
naming the iteration a failure happened at, and handing each iteration's controllers and
rollouts to a caller in memory (EM-GPS's guided step). What differs is a :class:`LoopStep`
plugged into :func:`run_loop`.

``history.json`` has one schema for every loop: the step's configuration (what a resume must
match), ``versions``, ``kernels`` (how the casadi kernels were evaluated: compiled or interpreted,
:func:`~emgps_casadi.compiled_kernels.kernel_report`), ``iterations``, ``completed_iterations``, ``records`` (one per condition
and evaluation, the step's record type) and the step's own entries (GPS: ``policy_fits``).
"""

from __future__ import annotations

import dataclasses
import json
from contextlib import contextmanager
from pathlib import Path
from typing import Protocol

import numpy as np

from ..errors import UsageError
from ..compiled_kernels import kernel_report
from ..files import package_versions, write_json
from . import run_folder


def _plain(value):
    # NumPy scalars and arrays that settings accept, as JSON data
    if isinstance(value, (np.generic, np.ndarray)):
        return value.tolist()
    raise TypeError(f"{type(value).__name__} is not JSON data")


def as_saved(config: dict) -> dict:
    """Return ``config`` as ``history.json`` holds it (so a resume compares like with like)."""
    return json.loads(json.dumps(config, default=_plain))


def check_iterations(iterations) -> int:
    """Return ``iterations`` as an int, refusing anything but an integer of at least 1."""
    if isinstance(iterations, bool) or not isinstance(iterations, (int, np.integer)) or iterations < 1:
        raise UsageError(f"iterations: must be an integer of at least 1, got {iterations!r}")
    return int(iterations)


def record_fields(record_type) -> tuple[set[str], set[str]]:
    """Return ``(all fields, required fields)`` of a record dataclass (what a saved record is checked against)."""
    fields = dataclasses.fields(record_type)
    return ({f.name for f in fields},
            {f.name for f in fields if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING})


@contextmanager
def in_condition(condition: int):
    """Mark a solver failure (a plain ``RuntimeError``) raised inside with the condition it happened for."""
    try:
        yield
    except RuntimeError as err:
        if type(err) is RuntimeError and not hasattr(err, "condition"):
            err.condition = condition
        raise


class LoopStep(Protocol):
    """What an algorithm plugs into :func:`run_loop`.

    Attributes
    ----------
    description : the progress bar's label
    conditions : the checked condition indices
    config : the run's configuration as ``history.json`` stores it (:func:`as_saved`); a resume must match it
    record_type : the dataclass of the step's records
    fitters : one dynamics fitter per condition whose buffers a resume refills, or ``None``
    buffer_length : iterations those buffers hold
    records : the records so far (the skeleton writes them)
    controllers : the current local controllers, one per condition
    """

    description: str
    conditions: list[int]
    config: dict
    record_type: type
    fitters: list | None
    buffer_length: int
    records: list
    controllers: list

    def resume_files(self, out: Path, start: int) -> list[Path]:
        """The step's own files a resume after ``start`` completed iterations needs."""

    def restore(self, out: Path, saved: dict, start: int) -> None:
        """Take up the run ``saved`` (its ``history.json``) after ``start`` completed iterations."""

    def begin(self, seeds: np.ndarray) -> None:
        """A fresh run's work before iteration 0 (GPS: evaluate the initial controllers)."""

    def iterate(self, i: int, seeds: np.ndarray) -> dict:
        """Run iteration ``i`` for every condition, append its records, return ``{condition: Trajectories}`` fitted on."""

    def save(self, out: Path, completed: int) -> None:
        """Write the step's own files after ``completed`` iterations (controllers, state, policy)."""

    def history(self) -> dict:
        """The step's own entries of ``history.json`` beside the records."""

    def finish(self, iterations: int, seeds: np.ndarray) -> bool:
        """Work after the last iteration (EM: evaluate the final controllers); ``True`` when records were added."""


def run_loop(step: LoopStep, iterations: int, out_dir=None, progress: bool = False, on_iteration=None, seed=0) -> list:
    """Run ``step`` for ``iterations`` iterations and return its records (see the module docstring).

    ``on_iteration(i, controllers, rollouts)`` is called after every iteration ``i`` this call runs,
    with the step's controllers and the ``{condition: Trajectories}`` it fitted them on. ``seed``
    gives every iteration, condition and use its own seed (:func:`.run_folder.iteration_seeds`), so a
    resumed run draws what the uninterrupted one did.

    Raises
    ------
    UsageError
        An ``out_dir`` that cannot be resumed (:mod:`.run_folder`).
    FloatingPointError, RuntimeError
        A diverged controller (its one-line message followed by the iteration), a solver failure (its
        message preceded by the iteration and condition); either says what ``out_dir`` keeps and is
        chained to the original error.
    """
    iterations = check_iterations(iterations)
    out = None if out_dir is None else Path(out_dir)
    start = 0
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        fields, required = record_fields(step.record_type)
        saved, start = run_folder.resume(out, step.config, iterations, required=tuple(step.config) + tuple(step.history()),
                                         record_fields=fields, record_required=required)
        if saved is not None:
            needed = list(step.resume_files(out, start))
            if step.fitters:
                needed += run_folder.buffered_rollout_files(out, step.conditions, start, step.buffer_length)
            run_folder.check_files(needed, start)
            step.restore(out, saved, start)
            if step.fitters:
                run_folder.refill_buffers(step.fitters, out, step.conditions, start, step.buffer_length)
    seeds = run_folder.iteration_seeds(seed, iterations, len(step.conditions))

    def write(completed):
        if out is not None:
            step.save(out, completed)
            write_json(out / run_folder.HISTORY, {
                **step.config, "versions": package_versions(), "kernels": kernel_report(), "iterations": iterations,
                "completed_iterations": completed, "records": [r.__dict__ for r in step.records], **step.history()})

    def failed(err, i):
        # where it happened and what is kept; a solver's message may run over lines, so it comes last
        kept = f"; {out} holds the {i} completed iterations" if out is not None and i > 0 else ""
        if isinstance(err, FloatingPointError):  # one line that names its condition already
            return FloatingPointError(f"{err} at iteration {i}{kept}")
        where = f"at iteration {i}" + (f", condition {err.condition}" if hasattr(err, "condition") else "")
        return RuntimeError(f"{where}{kept}: {err}")

    def guarded(fn, i, *args):
        try:
            return fn(*args)
        except (FloatingPointError, RuntimeError) as err:
            if type(err) not in (FloatingPointError, RuntimeError):
                raise  # a subclass (NotImplementedError, a library's own) keeps its own message
            raise failed(err, i) from err

    if start == 0 and not step.records:  # a fresh run (not one resumed after its iteration-0 records)
        guarded(step.begin, 0, seeds)
        if step.records:
            write(0)
        elif out is not None:
            step.save(out, 0)
    for i in run_folder.iterations_to_run(start, iterations, progress, step.description):
        fitted_on = guarded(step.iterate, i, i, seeds)
        if out is not None:
            for c, traj in fitted_on.items():
                traj.save(run_folder.rollout_file(out, i, c))
        write(i + 1)
        if on_iteration is not None:
            on_iteration(i, list(step.controllers), fitted_on)
    if guarded(step.finish, iterations, iterations, seeds):
        write(iterations)
    return step.records
