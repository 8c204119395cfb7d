"""Study: the three GPS baselines on the noisily measured point mass (SPEC §8).

Each of GPS:PI, GPS:iLQG and GPS:MD runs with its documented defaults on the two training
conditions, with the GPS-style dynamics fit (regression on the measured states, biased at
ϖ = 0.3, SPEC §2.5) and with the noise-aware fit, and — as the check that a failure under noise is
the fit's and not the implementation's — on the noise-free task with the GPS-style fit. GPS:PI
fits no dynamics, so it has one noisy row. Every iteration the local controllers and the global
policy are measured on fresh rollouts of the true system beside the exact-model optimum and the
noise-blind LQR (SPEC §10).

Writes ``OUT/<variant>_seed<N>/`` (each a resumable ``emgps run`` folder), ``OUT/results.json``,
``OUT/gps_baselines.md`` (the tables) and ``OUT/gps_baselines.png`` (learning curves).

Usage::

    python examples/gps_baselines.py [--out results/gps_baselines] [--seeds 2] [--jobs 2] [--quick]
"""

from __future__ import annotations

import argparse
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from emgps_casadi.config import load_task
from emgps_casadi.files import write_json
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


def markdown(table: dict, seeds: list, seconds: dict) -> str:
    lines = [f"Seeds {seeds}; per cell the mean over seeds (policy cost ± sd over seeds). Costs are the true "
             "cost-to-go on fresh rollouts; success is the paper's test; distance is at the tested state.", ""]
    lines += ["| variant | condition | iterations | global policy cost | policy success | policy distance "
              "| local controller cost | controller success | optimum / noise-blind LQR | minutes per run |",
              "|---|---|---|---|---|---|---|---|---|---|"]
    for name, conds in table.items():
        for c, rows in conds.items():
            last = rows[-1]
            ref = last["reference"]
            ref_s = f"{ref['oracle']:.1f} / {ref['lqr']:.1f}" if ref else "–"
            lines.append(
                f"| {name} | {c} | {last['iteration']} | {last['policy_cost']:.1f} ± {last['policy_cost_sd']:.1f} "
                f"| {last['policy_success']:.0%} | {last['policy_distance']:.2f} | {last['controller_cost']:.1f} "
                f"| {last['controller_success']:.0%} | {ref_s} | {seconds[name] / 60:.1f} |")
    lines += ["", "### Learning curves (global policy's true cost per iteration, condition 0 / 1)", ""]
    for name, conds in table.items():
        curve = " → ".join("/".join(f"{conds[c][i]['policy_cost']:.0f}" if "policy_cost" in conds[c][i] else
                                     f"({conds[c][i]['controller_cost']:.0f})" for c in conds)
                           for i in range(len(next(iter(conds.values())))))
        lines.append(f"- **{name}**: {curve}")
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
    print((out / "gps_baselines.md").read_text())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
