"""Timing of one figure: repeated calls, the median, and how many were made.

A figure is the median of ``repeat`` samples, each the mean of as many calls as fill
``min_time`` (so a 50 µs call is not timed by a clock that ticks in microseconds). All figures of
one :func:`~emgps_casadi.bench.suite.run_bench` run are measured in one process, one after the
other, so their ratios hold on a noisy machine.
"""

from __future__ import annotations

import statistics
import time
from typing import Callable, NamedTuple


class Figure(NamedTuple):
    """One measured figure."""

    key: str
    """Dotted name, e.g. ``"estep.numpy"``."""
    label: str
    seconds: float
    """Median seconds per call (or the one measurement, for ``repeats == 1``)."""
    repeats: int
    calls: int
    """Calls per sample."""
    detail: str = ""


def measure(fn: Callable[[], object], repeat: int = 5, min_time: float = 0.05, warmup: bool = True):
    """Return ``(median seconds per call, samples, calls per sample, last result)`` of ``fn()``."""
    out = fn() if warmup else None
    n = 1
    while True:
        t0 = time.perf_counter()
        for _ in range(n):
            out = fn()
        elapsed = time.perf_counter() - t0
        if elapsed >= min_time or n >= 4096:
            break
        n *= 4
    samples = [elapsed / n]
    for _ in range(repeat - 1):
        t0 = time.perf_counter()
        for _ in range(n):
            out = fn()
        samples.append((time.perf_counter() - t0) / n)
    return statistics.median(samples), len(samples), n, out


def once(fn: Callable[[], object]):
    """Return ``(seconds, result)`` of one call (a build, a whole run)."""
    t0 = time.perf_counter()
    out = fn()
    return time.perf_counter() - t0, out


def fmt_seconds(seconds: float) -> str:
    """Return ``seconds`` in µs, ms or s with three significant digits."""
    if seconds != seconds:  # NaN: not measured
        return "–"
    if seconds < 1e-3:
        return f"{seconds * 1e6:.3g} µs"
    if seconds < 1.0:
        return f"{seconds * 1e3:.3g} ms"
    return f"{seconds:.3g} s"
