"""The study's figures and ``report.md`` (SPEC §10), from ``summary.json`` and the cells' test rollouts."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..config import task_from_dict
from ..tasks import system_of
from ..evaluation.plots import plot_action_density, plot_cost_boxplots, plot_state_statistics, plot_success
from ..evaluation.protocol import Evaluation, TestSet
from ..rollouts import Trajectories
from .cells import cell_folder
from .variants import PAPER_VARIANTS


def _evaluations_of_first_seed(out: Path, summary: dict) -> dict:
    """Return ``{variant: Evaluation with trajectories}`` of each variant's first seed."""
    task = task_from_dict(summary["task"])
    test_set = TestSet.from_dict(summary["test_set"])
    test = system_of(test_set.task(task)).success_test()
    evs = {}
    for name in summary["config"]["variants"]:
        row = summary["variants"].get(name, {})
        if row.get("failed"):
            continue
        path = cell_folder(out, name, row["seeds"][0]) / "test_rollouts.npz"
        evs[name] = Evaluation.from_trajectories(Trajectories.load(path), test, test_set=test_set)
    return evs


evaluations_of_first_seed = _evaluations_of_first_seed


def write_figures(out, summary: dict, config, references: dict) -> list[str]:
    """Write the study's PNGs into ``out`` and return their file names."""
    out = Path(out)
    evs = _evaluations_of_first_seed(out, summary)
    paper = {n: evs[n] for n in PAPER_VARIANTS if n in evs}
    files = []

    def save(fig, name):
        fig.savefig(out / name, dpi=110)
        files.append(name)

    if evs:
        save(plot_cost_boxplots({**evs, **references}, title="true cost-to-go on the test set (first seed)"),
             "cost_boxplots.png")
    oracle = next(iter(references))  # the first yardstick: the exact-model optimum, or the noise-aware iLQG
    if paper:
        save(plot_state_statistics({**paper, oracle: references[oracle]},
                                   title="true states over the test experiments (first seed)"), "state_statistics.png")
        n_d = min(5, len(summary["test_set"]["conditions"]))
        n_r = min(5, config.n_rollouts)
        save(plot_action_density(paper, n_dists=n_d, n_rollouts=n_r, steps=slice(1, None),
                                 title=f"actions of {n_d} distributions × {n_r} rollouts (first step left out)"),
             "action_density.png")
    rows = {n: r for n, r in summary["variants"].items() if not r.get("failed")}
    save(plot_success({name: np.asarray(r["success"]["per_seed"], float) / r["success"]["n_experiments"]
                       for name, r in rows.items()},
                      ylabel="success rate on the test set", title="success over seeds (95 % t-interval)"),
         "success.png")
    curves = {name: np.asarray([pt[1] for pt in r["learning_curve"]], float).T for name, r in rows.items()
              if r.get("learning_curve")}
    samples = {name: [pt[0] for pt in rows[name]["learning_curve"]] for name in curves}
    if curves:
        save(plot_success(curves, samples, ylabel="success rate (training starts)",
                          title="sample efficiency: the global policy after each iteration"), "sample_efficiency.png")
    return files


def _fmt_ci(row) -> str:
    s = row["success"]
    ci = s["ci95"]
    text = f"{s['mean']:.1f} / {s['n_experiments']}"
    return text + (f" [{ci[0]:.1f}, {ci[1]:.1f}]" if ci else "")


def results_table(summary: dict) -> str:
    """Return the markdown table of every row of ``summary.json``."""
    lines = ["| variant | success (mean / N [95 % CI]) | per seed | cost median [q1, q3] | action var | final distance "
             "| its local controllers' success | learning rollouts | train min |",
             "|---|---|---|---|---|---|---|---|---|"]
    for name, r in summary["variants"].items():
        if r.get("failed"):
            lines.append(f"| {name} | failed on every seed | | | | | | | |")
            continue
        local = r.get("local_controllers")
        local_s = "–" if not local else f"{local['success']:.1f}" + (
            f" / {local['n_experiments']}" if "n_experiments" in local else "")
        av = "–" if r["action_var"] is None else f"{r['action_var']:.3g}"
        train = f"{r['train_seconds'] / 60:.1f}" if "train_seconds" in r else "–"
        label = name
        if "seeds_asked" in r and len(r["seeds"]) < r["seeds_asked"]:
            label = f"{name} (**{len(r['seeds'])} of {r['seeds_asked']} seeds**)"  # a failed cell is left out
        retried = sorted(int(s) for s, n in r.get("attempts", {}).items() if n > 1)
        if retried:
            label += f" (retried: seed {', '.join(map(str, retried))})"
        lines.append(f"| {label} | {_fmt_ci(r)} | {r['success']['per_seed']} | {r['cost_median']:.4g} "
                     f"[{r['cost_q1']:.4g}, {r['cost_q3']:.4g}] | {av} | {r['final_distance_mean']:.3g} | {local_s} "
                     f"| {r['learning_samples']} | {train} |")
    return "\n".join(lines)


def write_report(out, summary: dict, figures: list[str]) -> Path:
    """Write ``out/report.md``: the configuration, the results table, Theorem 1, the figures."""
    out = Path(out)
    cfg = summary["config"]
    test_set = summary["test_set"]
    if test_set.get("held_out"):
        tested = (f"test set: the task's {len(test_set['conditions'])} held-out targets × {cfg['n_rollouts']} "
                  "rollouts")
        local = ("'its local controllers' are the variant's final local controllers on their own training "
                 "conditions (each is made for one target)")
    else:
        tested = (f"test set {cfg['n_dists']} initial-state distributions (spread {cfg['test_spread']}, seed "
                  f"{cfg['test_seed']}) × {cfg['n_rollouts']} rollouts")
        local = ("'its local controllers' are the variant's final local controllers on the same test experiments "
                 "(each test start uses the controller of its training start)")
    lines = [f"# EM-GPS reproduction study: {summary['task']['name']}", "",
             f"Seeds {cfg['seeds']}; baselines {cfg['baseline_iterations']} iterations, EM-GPS "
             f"{cfg['em_iterations']} EM iterations of {cfg['em_rollouts']} rollouts per condition; {tested} on the "
             f"true system with measurement-noise variance {summary['task']['noise']['variance']}. Success is the "
             f"task's test (SPEC §10, §12); costs are the true cost-to-go of the global policy; {local}.", "",
             results_table(summary), "", "What each row measures:", ""]
    lines += [f"- **{name}**: {r['measures']}" for name, r in summary["variants"].items() if r.get("measures")]
    thm = [(name, seed, t) for name, r in summary["variants"].items() for seed, t in r.get("theorem1", {}).items()]
    if thm:
        lines += ["", "## Paper Theorem 1 (Σ_k tr (Σ^L_k)⁻¹ ≥ (nu² K²/C) Σ_c (Σ_k tr Σ̂^{0,c}_k)⁻¹)", "",
                  "| variant | seed | lhs | rhs | holds | local traces decreased |", "|---|---|---|---|---|---|"]
        lines += [f"| {n} | {s} | {t['lhs']:.4g} | {t['rhs']:.4g} | {t['holds']} | {t['trace_decreased']} |"
                  for n, s, t in thm]
    if summary["failed_cells"]:
        lines += ["", "## Failed cells", ""] + [f"- {f['variant']} seed {f['seed']}: {f['error']}"
                                               for f in summary["failed_cells"]]
    lines += ["", "## Figures", ""] + [f"![{f}]({f})" for f in figures]
    lines += ["", f"git revision {summary['git_revision']}; versions "
              + ", ".join(f"{k} {v}" for k, v in summary["versions"].items()), ""]
    path = out / "report.md"
    path.write_text("\n".join(lines))
    return path
