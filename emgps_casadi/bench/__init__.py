"""``emgps bench``: the figures of every pipeline stage, measured side by side in one run (:mod:`.suite`)."""

from .report import markdown, write_results
from .suite import run_bench

__all__ = ["run_bench", "write_results", "markdown"]
