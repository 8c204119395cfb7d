"""EM's figure: the loop's true cost-to-go and controller covariance per iteration (``emgps em``)."""

from __future__ import annotations

from matplotlib.figure import Figure
from matplotlib.ticker import MaxNLocator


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
