"""The benchmark's outputs: JSON (written atomically), a markdown table and the scaling plot."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..files import write_json
from ..platform_info import describe_blas
from .timing import fmt_seconds

TARGETS = {
    "build.mstep": "< 1 s cold", "build.smoother_warm": "< 0.2 s warm", "estep.pykalman": "≥ 100× the symbolic",
    "mstep.scipy_fd": "≥ 100× IPOPT", "em.iteration_newton": "≤ 30 ms", "em.iteration_paper": "< 20 ms",
    "pipeline.fit": "< 0.25 s", "pipeline.reproduce_quick": "< 90 s",
}
"""The performance targets the table shows beside the figures they apply to."""

SUMMARY = ("em.newton_hessian", "em.newton_hessian_interpreted", "em.stage_model", "em.riccati_step",
           "em.loglik_compiled", "em.iteration_newton", "em.iteration_newton_stagewise",
           "em.iteration_paper", "mstep.ipopt", "mstep.scipy_fd", "estep.symbolic_sx", "estep.symbolic_sx_compiled",
           "estep.numpy", "estep.pykalman",
           "build.mstep", "build.filter_hessian", "build.filter_hessian_cached", "build.smoother_warm", "pipeline.fit",
           "pipeline.env_steps", "pipeline.policy", "pipeline.reproduce_quick")
"""The figures of the summary table (the README's), in its order."""


def _value(fig: dict) -> str:
    if fig["key"].startswith("pipeline.env_steps"):
        return f"{fig['seconds']:,.0f} /s"
    return fmt_seconds(fig["seconds"])


def markdown(results: dict) -> str:
    """Return the figures as markdown tables (one per section, then the scaling grid)."""
    m = results["machine"]
    stamp = (f" at revision `{results['git_revision']}` on {results['date']}" if results.get("git_revision") else "")
    cpu = f" ({m['processor']})" if m.get("processor") else ""  # older results files have neither
    blas = f", BLAS {describe_blas(m['blas'])}" if "blas" in m else ""
    lines = [f"Measured by `emgps bench`{stamp} {'(quick mode) ' if results['quick'] else ''}on {m['cpus']} CPUs{cpu}, "
             f"{m['machine']}, Python {m['python']}, " + ", ".join(f"{k} {v}" for k, v in m["versions"].items() if v)
             + blas
             + (f"; casadi kernels {m['kernels']}" if m.get("kernels") else "") + f"; {results['seconds']:.0f} s in all.", ""]
    by_key = {f["key"]: f for figs in results["sections"].values() for f in figs}
    summary = [by_key[k] for k in SUMMARY if k in by_key]
    if summary:
        lines += ["**summary**", "", "| figure | median | target | notes |", "|---|---:|---|---|"]
        lines += [f"| {f['label']} | {_value(f)} | {TARGETS.get(f['key'], '')} | {f['detail']} |" for f in summary]
        lines.append("")
    for name, figs in results["sections"].items():
        lines += [f"**{name}**", "", "| figure | median | repeats | target | notes |", "|---|---:|---:|---|---|"]
        for f in figs:
            lines.append(f"| {f['label']} | {_value(f)} | {f['repeats']}×{f['calls']} | {TARGETS.get(f['key'], '')} "
                         f"| {f['detail']} |")
        lines.append("")
    rows = results["scaling"]
    if rows:
        lines += ["**scaling** (one condition; the fit is a fresh fit, its NLP built beforehand)", "",
                  "| K | N | E-step | M-step | fit | Newton Hessian | stage-wise Newton step |",
                  "|---:|---:|---:|---:|---:|---:|---:|"]
        for r in rows:
            lines.append(f"| {r['K']} | {r['N']} | {fmt_seconds(r['estep'])} | {fmt_seconds(r['mstep'])} | "
                         f"{fmt_seconds(r['fit'])} | {fmt_seconds(r['newton_hessian'])} | "
                         f"{fmt_seconds(r['newton_stagewise']) if 'newton_stagewise' in r else '–'} |")
        lines += ["", growth_note(rows) + " In the default quadratic mode EM observes one pseudo-observation "
                  "sequence, so E-step, M-step and Newton Hessian depend on N only through the fitted model; "
                  "the Newton Hessian is dense, (K·p)², and its assembly costs K³; the stage-wise step "
                  "(`EMSettings.newton_solver = \"stagewise\"`: its model, Jacobi scale and one Riccati pass) "
                  "never forms it."]
    return "\n".join(lines) + "\n"


def growth(rows: list[dict], along: str, stage: str) -> float | None:
    """Return the fitted exponent ``b`` of ``seconds ∝ along^b`` (the other size held at its first value)."""
    other = "N" if along == "K" else "K"
    base = rows[0][other]
    pts = [(r[along], r[stage]) for r in rows if r[other] == base]
    pts = sorted(set(pts))
    if len(pts) < 2:
        return None
    x, y = np.log([p[0] for p in pts]), np.log([p[1] for p in pts])
    return float(np.polyfit(x, y, 1)[0])


def growth_note(rows: list[dict]) -> str:
    """Return one line per stage saying how its time grows with K and N (an exponent of 1 is linear)."""
    parts = []
    for stage in ("estep", "mstep", "fit", "newton_hessian", "newton_stagewise"):
        if not all(stage in r for r in rows):
            continue
        bk, bn = growth(rows, "K", stage), growth(rows, "N", stage)
        parts.append(f"{stage} ∝ K^{bk:.2f} N^{bn:.2f}" if bk is not None and bn is not None else stage)
    return "Growth (log-log slopes): " + "; ".join(parts) + "."


def plot_scaling(rows: list[dict], path) -> None:
    """Write the scaling plot: seconds against K (left) and N (right), log-log, one line per stage."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import NullFormatter

    fig, axes = plt.subplots(1, 2, figsize=(9, 3.6), sharey=True)
    labels = {"estep": "E-step", "mstep": "M-step", "fit": "dynamics fit", "newton_hessian": "Newton Hessian",
              "newton_stagewise": "stage-wise Newton step"}
    labels = {k: v for k, v in labels.items() if all(k in r for r in rows)}
    for ax, along in zip(axes, ("K", "N")):
        other = "N" if along == "K" else "K"
        base = rows[0][other]
        sel = sorted((r for r in rows if r[other] == base), key=lambda r: r[along])
        for stage, label in labels.items():
            ax.loglog([r[along] for r in sel], [r[stage] for r in sel], "o-", label=label)
        x = np.array([r[along] for r in sel], float)
        ax.loglog(x, 1e-2 * x / x[0], "k:", lw=1, label="linear")
        ax.set_xticks(x, [str(int(v)) for v in x])
        ax.xaxis.set_minor_formatter(NullFormatter())
        ax.set_xlabel(f"{'horizon K' if along == 'K' else 'rollouts N'} ({other} = {base})")
        ax.grid(True, which="both", alpha=0.3)
    axes[0].set_ylabel("seconds")
    axes[1].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def write_results(results: dict, out) -> dict:
    """Write ``out`` (JSON), ``out`` with ``.md`` and ``_scaling.png``; return the paths written."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    write_json(out, results)
    md = out.with_suffix(".md")
    md.write_text(markdown(results))
    paths = {"json": out, "markdown": md}
    if results["scaling"]:
        png = out.with_name(out.stem + "_scaling.png")
        plot_scaling(results["scaling"], png)
        paths["plot"] = png
    return paths
