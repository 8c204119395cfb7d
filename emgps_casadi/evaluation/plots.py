"""Figures as functions that take data and return matplotlib objects (no ``plt.show()``)."""

from __future__ import annotations

import numpy as np
from matplotlib.figure import Figure
from matplotlib.patches import Ellipse
from matplotlib.ticker import MaxNLocator

from ..rollouts import Trajectories

SUCCESS_RADII = (0.8, 2.0)
"""Radii of the success ellipse around the target position (SPEC §10)."""


def plot_trajectories(traj: Trajectories, target, title: str = "") -> Figure:
    """Return a figure of the true paths in the plane and the distance to the target over time."""
    target = np.asarray(target, dtype=float)
    fig = Figure(figsize=(10, 4.2), layout="constrained")
    ax_xy, ax_d = fig.subplots(1, 2)
    colors = {c: f"C{i}" for i, c in enumerate(np.unique(traj.condition))}
    for n in range(traj.N):
        col = colors[traj.condition[n]]
        ax_xy.plot(traj.observations[n, :, 0], traj.observations[n, :, 1], ".", color=col, ms=2, alpha=0.3)
        ax_xy.plot(traj.states[n, :, 0], traj.states[n, :, 1], "-", color=col, lw=1, alpha=0.8)
        ax_xy.plot(*traj.states[n, 0, :2], "o", color=col, ms=4)
        dist = np.linalg.norm(traj.states[n, :, :2] - target[:2], axis=1)
        ax_d.plot(np.arange(traj.K + 1), dist, color=col, lw=1, alpha=0.8)
    ax_xy.add_patch(Ellipse(target[:2], 2 * SUCCESS_RADII[0], 2 * SUCCESS_RADII[1], fill=False, ls="--", color="k"))
    ax_xy.plot(*target[:2], "k*", ms=12, label="target")
    ax_xy.set(xlabel="px", ylabel="py", title="true paths (lines) and measurements (dots)")
    ax_xy.legend(loc="best")
    ax_d.set(xlabel="step k", ylabel="|p_k - p*|", title="distance to the target", yscale="log")
    if title:
        fig.suptitle(title)
    return fig


def plot_em_history(records, title: str = "") -> Figure:
    """Return a figure of the EM loop: true cost-to-go (± s.e.) and Σ_k tr Σ_k per iteration and condition.

    ``records`` are :class:`~emgps_casadi.em.LoopRecord` objects or their dicts.
    """
    rows = [r if isinstance(r, dict) else r.__dict__ for r in records]
    fig = Figure(figsize=(10, 4.2), layout="constrained")
    ax_c, ax_s = fig.subplots(1, 2)
    for i, c in enumerate(sorted({r["condition"] for r in rows})):
        rs = sorted((r for r in rows if r["condition"] == c), key=lambda r: r["iteration"])
        it = [r["iteration"] for r in rs]
        ax_c.errorbar(it, [r["true_cost"] for r in rs], yerr=[r["true_cost_se"] for r in rs], marker="o",
                      color=f"C{i}", label=f"condition {c}", capsize=3)
        ax_s.plot(it, [r["trace_sum"] for r in rs], marker="o", color=f"C{i}", label=f"condition {c}")
    ax_c.set(xlabel="EM iteration", ylabel="true cost-to-go Σ_k Y_k", title="cost on the true system")
    ax_s.set(xlabel="EM iteration", ylabel="Σ_k tr Σ_k", title="controller covariance", yscale="log")
    for ax in (ax_c, ax_s):
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax_c.legend()
    if title:
        fig.suptitle(title)
    return fig
