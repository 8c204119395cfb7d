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


def plot_em_against_references(runs: dict, title: str = "", reference_success: dict | None = None) -> Figure:
    """Return a figure of cost-to-go and success per EM iteration, with the exact-model yardsticks.

    ``runs`` maps a label (e.g. ``"drift start"``) to a list of runs (one per seed), each a list of
    loop-record dicts (``iteration``, ``condition``, ``true_cost``, ``success_rate``, ``reference``).
    Per label and condition the mean over seeds is drawn with the range over seeds shaded; the
    exact-model optimum and the noise-blind LQR are horizontal lines: their expected costs from
    the records' ``reference``, their success rates from ``reference_success``
    (``{condition: {"oracle": rate, "lqr": rate}}``) when given.
    """
    fig = Figure(figsize=(11, 4.4 * max(1, len(runs))), layout="constrained")
    axes = fig.subplots(max(1, len(runs)), 2, squeeze=False)
    for row, (label, seeds) in enumerate(runs.items()):
        ax_c, ax_s = axes[row]
        conditions = sorted({r["condition"] for run in seeds for r in run})
        for j, c in enumerate(conditions):
            its = sorted({r["iteration"] for r in seeds[0] if r["condition"] == c})
            cost = np.array([[next(r["true_cost"] for r in run if r["condition"] == c and r["iteration"] == i)
                              for i in its] for run in seeds])
            succ = 100 * np.array([[next(r["success_rate"] for r in run if r["condition"] == c and r["iteration"] == i)
                                    for i in its] for run in seeds])
            col = f"C{j}"
            for ax, val in ((ax_c, cost), (ax_s, succ)):
                ax.plot(its, val.mean(0), "o-", color=col, label=f"condition {c} (mean of {len(seeds)})")
                ax.fill_between(its, val.min(0), val.max(0), color=col, alpha=0.2)
            ref = next((r["reference"] for r in seeds[0] if r["condition"] == c and r.get("reference")), None)
            if ref:
                ax_c.axhline(ref["oracle"], color=col, ls="--", lw=1, label=f"optimum c{c} ({ref['oracle']:.1f})")
                ax_c.axhline(ref["lqr"], color=col, ls=":", lw=1, label=f"noise-blind LQR c{c} ({ref['lqr']:.1f})")
            if reference_success and c in reference_success:
                rs = reference_success[c]
                ax_s.axhline(100 * rs["oracle"], color=col, ls="--", lw=1, label=f"optimum c{c} ({100 * rs['oracle']:.0f} %)")
                ax_s.axhline(100 * rs["lqr"], color=col, ls=":", lw=1, label=f"noise-blind LQR c{c} ({100 * rs['lqr']:.0f} %)")
        ax_c.set(xlabel="EM iteration", ylabel="true cost-to-go", title=f"{label}: cost on the true system",
                 yscale="log")
        ax_s.set(xlabel="EM iteration", ylabel="success (%)", title=f"{label}: paper's success test", ylim=(-3, 100))
        for ax in (ax_c, ax_s):
            ax.xaxis.set_major_locator(MaxNLocator(integer=True))
            ax.legend(fontsize=7)
    if title:
        fig.suptitle(title)
    return fig
