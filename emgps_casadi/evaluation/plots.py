"""Figures as functions that take data and return matplotlib objects (no ``plt.show()``)."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
from matplotlib.figure import Figure
from matplotlib.patches import Ellipse
from matplotlib.ticker import MaxNLocator

from ..rollouts import Trajectories
from ..errors import UsageError

if TYPE_CHECKING:  # for the annotations only: the figures read the evaluations' attributes
    from .protocol import Evaluation

def plot_trajectories(traj: Trajectories, target, title: str = "", radii=None) -> Figure:
    """Return a figure of the true paths in the plane and the distance to the target over time.

    ``radii``: the success test's position ellipse to draw around the target (default: the
    paper's, :class:`~emgps_casadi.evaluation.success_test.SuccessTest`).
    """
    from .success_test import SuccessTest

    target = np.asarray(target, dtype=float)
    radii = SuccessTest().position_radii if radii is None else radii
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
    ax_xy.add_patch(Ellipse(target[:2], 2 * radii[0], 2 * radii[1], fill=False, ls="--", color="k"))
    ax_xy.plot(*target[:2], "k*", ms=12, label="target")
    ax_xy.set(xlabel="px", ylabel="py", title="true paths (lines) and measurements (dots)")
    ax_xy.legend(loc="best")
    ax_d.set(xlabel="step k", ylabel="|p_k - p*|", title="distance to the target", yscale="log")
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


# -- the figures of the evaluation protocol (SPEC §10) ------------------------------------------


def _with_trajectories(evaluations: dict) -> dict:
    if not evaluations:
        raise UsageError("evaluations: need at least one variant")
    for name, ev in evaluations.items():
        if getattr(ev, "trajectories", None) is None:
            raise UsageError(f"evaluations[{name!r}]: has no trajectories (an evaluation read from JSON keeps "
                             "only the per-experiment scores)")
    return evaluations


def plot_cost_boxplots(evaluations: dict[str, Evaluation], title: str = "") -> Figure:
    """Return a figure with one box of the true cost-to-go ``Σ_k Y_k`` per variant (SPEC §10).

    ``evaluations`` maps a variant's label to its :class:`~emgps_casadi.evaluation.Evaluation`.
    """
    if not evaluations:
        raise UsageError("evaluations: need at least one variant")
    fig = Figure(figsize=(1.6 * len(evaluations) + 2.5, 4.2), layout="constrained")
    ax = fig.subplots()
    labels = list(evaluations)
    ax.boxplot([evaluations[v].cost_to_go for v in labels], showmeans=True)
    ax.set_xticks(np.arange(1, len(labels) + 1), labels)
    n = {evaluations[v].n_experiments for v in labels}
    costs = np.concatenate([evaluations[v].cost_to_go for v in labels])
    if costs.min() > 0 and costs.max() > 50 * costs.min():
        ax.set_yscale("log")  # a diverged rollout (10⁶ and more) would flatten every box
    ax.tick_params(axis="x", labelrotation=20)
    ax.set(ylabel="true cost-to-go Σ_k Y_k",
           title=f"cost over {n.pop() if len(n) == 1 else 'the'} test experiments (triangle: mean)")
    if title:
        fig.suptitle(title)
    return fig


def plot_state_statistics(evaluations: dict[str, Evaluation], title: str = "") -> Figure:
    """Return a figure of the mean ± std over the test experiments of ``x, y`` and of ``ẋ, ẏ`` against the step.

    One colour per variant (baseline beside EM), solid for the first coordinate, dashed for the
    second; the band is ± one standard deviation of the true states over the experiments.
    """
    evaluations = _with_trajectories(evaluations)
    fig = Figure(figsize=(11, 4.2), layout="constrained")
    ax_p, ax_v = fig.subplots(1, 2)
    for i, (name, ev) in enumerate(evaluations.items()):
        states = ev.trajectories.states
        steps = np.arange(states.shape[1])
        mean, std = states.mean(axis=0), states.std(axis=0)
        for ax, dims, names in ((ax_p, (0, 1), ("x", "y")), (ax_v, (2, 3), ("ẋ", "ẏ"))):
            for d, ls, coord in zip(dims, ("-", "--"), names):
                ax.plot(steps, mean[:, d], ls, color=f"C{i}", label=f"{name}: {coord}")
                ax.fill_between(steps, mean[:, d] - std[:, d], mean[:, d] + std[:, d], color=f"C{i}", alpha=0.15)
    ax_p.set(xlabel="step k", ylabel="position", title="true position, mean ± std over the tests")
    ax_v.set(xlabel="step k", ylabel="velocity", title="true velocity, mean ± std over the tests")
    for ax in (ax_p, ax_v):
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
        ax.legend(fontsize=7)
    if title:
        fig.suptitle(title)
    return fig


def _first_experiments(ev, n_dists: int, n_rollouts: int) -> np.ndarray:
    """Return the indices of the first ``n_rollouts`` experiments of the first ``n_dists`` test distributions."""
    dist = ev.distribution
    keep = []
    for j in np.unique(dist)[:n_dists]:
        keep.extend(np.flatnonzero(dist == j)[:n_rollouts])
    return np.asarray(keep, dtype=int)


def plot_action_density(evaluations: dict[str, Evaluation], n_dists: int = 5, n_rollouts: int = 5,
                        steps: slice | None = None, title: str = "") -> Figure:
    """Return a figure of the kernel density of the actions, one panel per action dimension, one line per variant.

    The actions of all steps of the first ``n_rollouts`` rollouts of the first ``n_dists`` test
    distributions (SPEC §10: 5 × 5) are pooled; the width of the peak around the hovering
    action shows how much measurement noise a policy passes on to its actions. ``steps``
    restricts the pooled steps (default: all); under velocity actuation the first action moves
    the mass most of the way to the target (|u| ≈ 300), and ``slice(1, None)`` leaves it out so
    it does not widen the kernel's bandwidth.
    """
    from scipy.stats import gaussian_kde

    for name, value in (("n_dists", n_dists), ("n_rollouts", n_rollouts)):
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
            raise UsageError(f"{name}: must be a positive integer, got {value!r}")
    evaluations = _with_trajectories(evaluations)
    steps = slice(None) if steps is None else steps
    actions = {name: ev.trajectories.actions[_first_experiments(ev, n_dists, n_rollouts), steps].reshape(
        -1, ev.trajectories.nu) for name, ev in evaluations.items()}
    if any(a.size == 0 for a in actions.values()):
        raise UsageError(f"steps: {steps!r} selects no action")
    nu = next(iter(actions.values())).shape[1]
    fig = Figure(figsize=(5 * nu, 4.2), layout="constrained")
    axes = np.atleast_1d(fig.subplots(1, nu))
    for d, ax in enumerate(axes):
        pooled = np.concatenate([a[:, d] for a in actions.values()])
        lo, hi = pooled.min(), pooled.max()
        pad = 0.05 * (hi - lo) if hi > lo else 1.0
        grid = np.linspace(lo - pad, hi + pad, 1000)
        for i, (name, a) in enumerate(actions.items()):
            label = f"{name} ({a.shape[0]} actions)"
            if np.ptp(a[:, d]) == 0:  # a point mass has no kernel density (singular covariance)
                ax.axvline(a[0, d], color=f"C{i}", label=label)
            else:
                ax.plot(grid, gaussian_kde(a[:, d])(grid), color=f"C{i}", label=label)
        ax.set(xlabel=f"u[{d}]", ylabel="density", title=f"action u[{d}]: {n_dists} starts × {n_rollouts} rollouts")
        ax.legend(fontsize=7)
    if title:
        fig.suptitle(title)
    return fig


def _mean_and_ci(values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Return the mean over the seeds (axis 0) and the half-width of its 95 % t-interval (0 for one seed)."""
    from scipy.stats import t

    n = values.shape[0]
    mean = values.mean(axis=0)
    if n < 2:
        return mean, np.zeros_like(mean)
    return mean, t.ppf(0.975, n - 1) * values.std(axis=0, ddof=1) / np.sqrt(n)


def plot_success(successes: dict, samples: dict | None = None, ylabel: str = "success rate",
                 title: str = "") -> Figure:
    """Return a figure of the success per variant over seeds, and against the number of learning samples.

    Parameters
    ----------
    successes : ``{variant: values}``. Without ``samples``: the success (rate or count, as
        ``ylabel`` says) of each seed, shape [n_seeds]. With ``samples``: the success of each
        seed at each point of the learning curve, shape [n_seeds, n_points] (or [n_points] for
        one seed). A variant given as curves without ``samples`` shows its last point in the bars.
    samples : ``{variant: counts}``, the number of learning samples [n_points] at each point;
        variants without an entry appear in the bars only.

    The bars are the mean over seeds (with ``samples``: at the last point) with a 95 %
    t-interval; the second panel, drawn when ``samples`` is given, is success against samples.
    """
    if not successes:
        raise UsageError("successes: need at least one variant")
    samples = {} if samples is None else dict(samples)
    unknown = [v for v in samples if v not in successes]
    if unknown:
        raise UsageError(f"samples: variants {unknown} have no successes")
    curves = {}
    for name, values in successes.items():
        values = np.asarray(values, dtype=float)
        if name in samples:
            counts = np.asarray(samples[name], dtype=float).reshape(-1)
            values = values.reshape(1, -1) if values.ndim == 1 else values
            if values.ndim != 2 or values.shape[1] != counts.size:
                raise UsageError(f"successes[{name!r}]: need shape [n_seeds, {counts.size}] to match "
                                 f"samples[{name!r}], got {np.shape(successes[name])}")
            curves[name] = (counts, values)
        elif values.ndim not in (1, 2) or values.size == 0:
            raise UsageError(f"successes[{name!r}]: need one value per seed (or a curve per seed), "
                             f"got shape {values.shape}")
    fig = Figure(figsize=(11 if curves else 1.4 * len(successes) + 3, 4.2), layout="constrained")
    axes = fig.subplots(1, 2) if curves else [fig.subplots()]
    ax_b = axes[0]
    names = list(successes)
    finals = [curves[v][1][:, -1] if v in curves else np.asarray(successes[v], dtype=float) for v in names]
    finals = [f[:, -1] if f.ndim == 2 else f for f in finals]
    stats = [_mean_and_ci(f) for f in finals]
    # the t-interval is symmetric, success is not negative: clip the lower whisker at 0
    low = [min(h, m) if np.isfinite(h) else h for m, h in stats]
    ax_b.bar(np.arange(len(names)), [m for m, _ in stats], yerr=[low, [h for _, h in stats]], capsize=4,
             color=[f"C{i}" for i in range(len(names))])
    ax_b.set_xticks(np.arange(len(names)), [f"{v}\n({f.size} seeds)" for v, f in zip(names, finals)])
    ax_b.tick_params(axis="x", labelrotation=20)
    ax_b.set(ylabel=ylabel, title="success (mean over seeds, 95 % CI)")
    if curves:
        ax_s = axes[1]
        for name, (counts, values) in curves.items():
            mean, half = _mean_and_ci(values)
            ax_s.errorbar(counts, mean, yerr=half, marker="o", capsize=3, color=f"C{names.index(name)}", label=name)
        ax_s.set(xlabel="learning samples (rollouts)", ylabel=ylabel, title="sample efficiency")
        ax_s.legend(fontsize=7)
    if title:
        fig.suptitle(title)
    return fig
