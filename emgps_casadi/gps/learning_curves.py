"""Learning curves of a GPS or EM-GPS run: the local controllers' and the global policy's true cost and
success per iteration (``emgps run``)."""

from __future__ import annotations

import numpy as np
from matplotlib.figure import Figure


def _field(record, name):
    return record[name] if isinstance(record, dict) else getattr(record, name)


def plot_gps_history(records, title: str = "") -> Figure:
    """Return a figure of the true cost-to-go (left, log scale) and the success rate (right) per iteration.

    ``records`` are :class:`~emgps_casadi.gps.GPSRecord` or their dicts (``history.json``). Per
    condition: the local controller (dashed), the global policy (solid), and the exact-model
    optimum and the noise-blind LQR as horizontal lines where the task has them (SPEC §10).
    """
    fig = Figure(figsize=(10, 4))
    ax_cost, ax_succ = fig.subplots(1, 2)
    conditions = sorted({_field(r, "condition") for r in records})
    for c in conditions:
        rows = sorted((r for r in records if _field(r, "condition") == c), key=lambda r: _field(r, "iteration"))
        it = np.array([_field(r, "iteration") for r in rows])
        for who, style in (("controller", "--"), ("policy", "-")):
            pairs = [(i, _field(r, who)) for i, r in zip(it, rows) if _field(r, who)]
            if not pairs:
                continue
            x = [i for i, _ in pairs]
            line, = ax_cost.plot(x, [m["true_cost"] for _, m in pairs], style, marker="o", ms=3,
                                 label=f"condition {c}: {'local controller' if who == 'controller' else 'global policy'}")
            ax_succ.plot(x, [m["success_rate"] for _, m in pairs], style, marker="o", ms=3, color=line.get_color())
        ref = _field(rows[0], "reference")
        if ref:
            ax_cost.axhline(ref["oracle"], color="k", lw=0.8, ls=":")
            ax_cost.axhline(ref["lqr"], color="tab:red", lw=0.8, ls=":")
    if any(_field(r, "reference") for r in records):
        ax_cost.plot([], [], "k:", lw=0.8, label="exact-model optimum")
        ax_cost.plot([], [], ":", color="tab:red", lw=0.8, label="noise-blind LQR")
    ax_cost.set_yscale("log")
    ax_cost.set_xlabel("iteration")
    ax_cost.set_ylabel("true cost-to-go")
    ax_cost.legend(fontsize=7)
    ax_succ.set_xlabel("iteration")
    ax_succ.set_ylabel("success rate (paper's test)")
    ax_succ.set_ylim(-0.02, 1.02)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return fig


def emgps_rows(em_records, policy_records) -> list[dict]:
    """Return EM-GPS's history as rows of :func:`plot_gps_history`: EM's local controllers beside the global policy."""
    policy = {(p["iteration"], p["condition"]): p for p in policy_records}
    rows = []
    for r in em_records:
        r = r if isinstance(r, dict) else r.__dict__
        ctl = {k: r[k] for k in ("true_cost", "true_cost_se", "final_distance", "success_rate")}
        rows.append({"iteration": r["iteration"], "condition": r["condition"], "controller": ctl,
                     "policy": policy.get((r["iteration"], r["condition"])), "reference": r["reference"]})
    return rows
