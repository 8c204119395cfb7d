"""Study: the three GPS baselines on the noisily measured point mass (SPEC §8).

Each of GPS:PI, GPS:iLQG and GPS:MD runs with its documented defaults on the two training
conditions, with the GPS-style dynamics fit (regression on the measured states, biased at
ϖ = 0.3, SPEC §2.5) and with the noise-aware fit, and — as the check that a failure under noise is
the fit's and not the implementation's — on the noise-free task with the GPS-style fit. GPS:PI
fits no dynamics, so it has one noisy row. Every iteration the local controllers and the global
policy are measured on fresh rollouts of the true system beside the exact-model optimum and the
noise-blind LQR (SPEC §10).

Writes ``OUT/<variant>_seed<N>/`` (each a resumable ``emgps run`` folder), ``OUT/results.json``,
``OUT/gps_baselines.md`` (the tables and what they show, every figure taken from the results and
stamped with the git revision) and ``OUT/gps_baselines.png`` (learning curves); ``--doc DIR``
copies both into ``DIR`` (``docs/``).

Usage::

    python examples/gps_baselines.py [--out results/gps_baselines] [--seeds 2] [--jobs 2] [--quick] [--doc docs]
"""

from __future__ import annotations

import argparse
import datetime
import shutil
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from emgps_casadi.config import load_task
from emgps_casadi.files import git_revision, write_json
from emgps_casadi.gps import GPSSettings, run_gps

ROOT = Path(__file__).resolve().parents[1]
TASK = ROOT / "models" / "pointmass.toml"

VARIANTS = {
    # name: (algorithm, identification, measurement-noise variance)
    "gps-pi": ("gps-pi", "gps", 0.3),
    "gps-ilqg/gps-fit": ("gps-ilqg", "gps", 0.3),
    "gps-ilqg/noise-aware": ("gps-ilqg", "noise-aware", 0.3),
    "gps-md/gps-fit": ("gps-md", "gps", 0.3),
    "gps-md/noise-aware": ("gps-md", "noise-aware", 0.3),
    "gps-pi/noise-free": ("gps-pi", "gps", 0.0),
    "gps-ilqg/noise-free": ("gps-ilqg", "gps", 0.0),
    "gps-md/noise-free": ("gps-md", "gps", 0.0),
}


def run_variant(args) -> tuple[str, int, list, float]:
    name, seed, out, iterations, quick = args
    algorithm, identification, noise = VARIANTS[name]
    task = load_task(TASK).replace(noise__variance=noise)
    extra = dict(rollouts_per_condition=5, evaluation_rollouts=10) if quick else {}
    settings = GPSSettings(algorithm=algorithm, identification=identification, seed=seed, **extra)
    t0 = time.perf_counter()
    res = run_gps(task, settings, iterations=iterations, out_dir=Path(out) / f"{name.replace('/', '_')}_seed{seed}")
    return name, seed, [r.__dict__ for r in res.records], time.perf_counter() - t0


def summarise(results: dict) -> dict:
    """Per variant and condition, per iteration: mean over seeds of the policy's and controller's figures."""
    table = {}
    for name, runs in results.items():
        rows = {}
        for run in runs:
            for r in run["records"]:
                rows.setdefault((r["condition"], r["iteration"]), []).append(r)
        table[name] = {}
        for (c, i), rs in sorted(rows.items()):
            entry = {"controller_cost": float(np.mean([r["controller"]["true_cost"] for r in rs])),
                     "controller_success": float(np.mean([r["controller"]["success_rate"] for r in rs])),
                     "controller_distance": float(np.mean([r["controller"]["final_distance"] for r in rs]))}
            if rs[0]["policy"]:
                entry.update(policy_cost=float(np.mean([r["policy"]["true_cost"] for r in rs])),
                             policy_cost_sd=float(np.std([r["policy"]["true_cost"] for r in rs])),
                             policy_success=float(np.mean([r["policy"]["success_rate"] for r in rs])),
                             policy_distance=float(np.mean([r["policy"]["final_distance"] for r in rs])))
            entry["reference"] = rs[0]["reference"]
            table[name].setdefault(str(c), []).append({"iteration": i, **entry})
    return table


LABELS = {"gps-pi": "GPS:PI", "gps-ilqg/gps-fit": "GPS:iLQG, GPS-style fit", "gps-ilqg/noise-aware": "GPS:iLQG, noise-aware fit",
          "gps-md/gps-fit": "GPS:MD, GPS-style fit", "gps-md/noise-aware": "GPS:MD, noise-aware fit",
          "gps-pi/noise-free": "GPS:PI, noise-free", "gps-ilqg/noise-free": "GPS:iLQG, noise-free",
          "gps-md/noise-free": "GPS:MD, noise-free"}

INTRO = """# The GPS baselines on the noisy point mass

`examples/gps_baselines.py` runs GPS:PI (PI²-GPS), GPS:iLQG (PILQR-GPS) and GPS:MD (mirror-descent
GPS) with their documented defaults (`GPSSettings`, `ALGORITHM_DEFAULTS`) on both training
conditions. GPS:iLQG and GPS:MD each run with the GPS-style dynamics fit (regression on the
measured states with the GMM prior, biased at ϖ = 0.3, SPEC §2.5) and with the noise-aware fit (the
true states latent). The noise-free rows are the implementation check: the same algorithm with the
GPS-style fit on the task without measurement noise, where that fit is unbiased. After every
iteration the global policy and the local controllers are measured on fresh rollouts of the true
system. Costs are the true cost-to-go, success is the paper's test (SPEC §10) and distance is the
mean distance at the tested state. Everything below is written by the script from its results.
"""


def stamp() -> str:
    return f"Generated by `examples/gps_baselines.py` at revision `{git_revision()}` on {datetime.date.today().isoformat()}."


def findings(table: dict) -> list[str]:
    """What the table shows, each figure computed from it."""
    def last(name, c):
        return table[name][c][-1]

    def gap(name):
        return " / ".join(f"{100 * (last(name, c)['policy_cost'] / last(name, c)['reference']['oracle'] - 1):+.0f} %"
                          for c in table[name])

    def rise(name):
        """The largest factor by which the policy's cost rose from one iteration to the next (a divergent step)."""
        best = (0.0, None)
        for c, rows in table[name].items():
            costs = [(r["iteration"], r["policy_cost"]) for r in rows if "policy_cost" in r]
            for (_, a), (i, b) in zip(costs, costs[1:]):
                best = max(best, (b / a, i), key=lambda t: t[0])
        return best

    out = ["", "## What this shows", ""]
    md = [n for n in ("gps-md/gps-fit", "gps-md/noise-aware", "gps-md/noise-free") if n in table]
    if md:
        out.append("- **GPS:MD's global policy against the optimum** at the last iteration (condition 0 / 1): "
                   + "; ".join(f"{LABELS[n]} {gap(n)}" for n in md) + ". The largest rise of its cost from one iteration to the next: "
                   + "; ".join(f"{LABELS[n]} ×{rise(n)[0]:.3g} (iteration {rise(n)[1]})" for n in md)
                   + " (below 1: it fell at every iteration).")
    noisy = [n for n in table if "noise-free" not in n]
    if noisy:
        best = max(last(n, c)["policy_success"] for n in noisy for c in table[n])
        out.append(f"- **Success under noise**: at most {best:.0%} for any baseline's policy (the paper's test needs "
                   "`u_{K−1}` inside the (0.4, 1.5) ellipse; GPS's controllers keep action noise of variance about 1 "
                   "for exploration, and their policies inherit it through `Σ^L`: the gap EM-GPS is meant to close).")
    for n in ("gps-ilqg/gps-fit", "gps-ilqg/noise-aware", "gps-ilqg/noise-free"):
        if n in table:
            out.append(f"- **{LABELS[n]}**: final distance "
                       + " / ".join(f"{last(n, c)['policy_distance']:.2f}" for c in table[n])
                       + ", cost " + " / ".join(f"{last(n, c)['policy_cost']:.0f}" for c in table[n])
                       + f" after {last(n, '0')['iteration']} iterations.")
    if "gps-pi" in table:
        first = table["gps-pi"]
        out.append("- **GPS:PI** moves its drift start's cost by " + " / ".join(
            f"{100 * (first[c][-1]['policy_cost'] / first[c][1]['policy_cost'] - 1):+.0f} %" for c in first)
            + " from its first policy to its last: PI² moves the feed-forward by about one exploration standard "
              "deviation per iteration.")
    return out


def markdown(table: dict, seeds: list, seconds: dict) -> str:
    lines = [INTRO, stamp(), "", f"Seeds {seeds}; per cell the mean over seeds (policy cost ± sd over seeds). "
             "Costs are the true cost-to-go on fresh rollouts; success is the paper's test; distance is at the "
             "tested state.", ""]
    lines += ["| variant | condition | iterations | global policy cost | policy success | policy distance "
              "| local controller cost | controller success | optimum / noise-blind LQR |",
              "|---|---|---|---|---|---|---|---|---|"]
    for name, conds in table.items():
        for c, rows in conds.items():
            last = rows[-1]
            ref = last["reference"]
            ref_s = f"{ref['oracle']:.1f} / {ref['lqr']:.1f}" if ref else "–"
            lines.append(
                f"| {name} | {c} | {last['iteration']} | {last['policy_cost']:.1f} ± {last['policy_cost_sd']:.1f} "
                f"| {last['policy_success']:.0%} | {last['policy_distance']:.2f} | {last['controller_cost']:.1f} "
                f"| {last['controller_success']:.0%} | {ref_s} |")
    lines += ["", "### Learning curves (global policy's true cost per iteration, condition 0 / 1)", ""]
    for name, conds in table.items():
        curve = " → ".join("/".join(f"{conds[c][i]['policy_cost']:.0f}" if "policy_cost" in conds[c][i] else
                                     f"({conds[c][i]['controller_cost']:.0f})" for c in conds)
                           for i in range(len(next(iter(conds.values())))))
        lines.append(f"- **{name}**: {curve}")
    lines += ["", "![learning curves](gps_baselines.png)"] + findings(table)
    return "\n".join(lines) + "\n"


def figure(table: dict) -> Figure:
    fig = Figure(figsize=(11, 4.2), layout="constrained")
    axes = fig.subplots(1, 2)
    for ax, c in zip(axes, ("0", "1")):
        for name, conds in table.items():
            rows = [r for r in conds.get(c, []) if "policy_cost" in r]
            if rows:
                ax.plot([r["iteration"] for r in rows], [r["policy_cost"] for r in rows], marker="o", ms=3,
                        ls="--" if "noise-free" in name else "-", label=name)
        ref = next(iter(table.values()))[c][0]["reference"]
        if ref:
            ax.axhline(ref["oracle"], color="k", lw=0.8, ls=":", label="exact-model optimum")
            ax.axhline(ref["lqr"], color="tab:red", lw=0.8, ls=":", label="noise-blind LQR")
        ax.set(yscale="log", xlabel="iteration", ylabel="global policy: true cost-to-go", title=f"condition {c}")
    axes[1].legend(fontsize=7)
    return fig


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", default=str(ROOT / "results" / "gps_baselines"))
    parser.add_argument("--seeds", type=int, default=2)
    parser.add_argument("--iterations", type=int, default=None, help="default: the task file's (10)")
    parser.add_argument("--jobs", type=int, default=2, help="runs in parallel (processes)")
    parser.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    parser.add_argument("--quick", action="store_true", help="2 iterations, 1 seed, few rollouts")
    parser.add_argument("--doc", default=None, help="also copy the markdown and the figure into this folder (docs)")
    args = parser.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    seeds = [0] if args.quick else list(range(args.seeds))
    iterations = 2 if args.quick else args.iterations
    jobs = [(name, seed, str(out), iterations, args.quick) for name in args.variants for seed in seeds]
    results, seconds = {name: [] for name in args.variants}, {name: 0.0 for name in args.variants}
    if args.jobs > 1 and len(jobs) > 1:
        with ProcessPoolExecutor(args.jobs) as pool:
            finished = list(pool.map(run_variant, jobs))
    else:
        finished = [run_variant(j) for j in jobs]
    for name, seed, records, sec in finished:
        results[name].append({"seed": seed, "records": records})
        seconds[name] += sec / len(seeds)
    table = summarise(results)
    write_json(out / "results.json", {"seeds": seeds, "table": table, "runs": results, "seconds": seconds})
    (out / "gps_baselines.md").write_text(markdown(table, seeds, seconds))
    figure(table).savefig(out / "gps_baselines.png", dpi=110)
    if args.doc:
        Path(args.doc).mkdir(parents=True, exist_ok=True)  # a new folder, not a traceback after the run
        for name in ("gps_baselines.md", "gps_baselines.png"):
            shutil.copyfile(out / name, Path(args.doc) / name)
    print((out / "gps_baselines.md").read_text())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
