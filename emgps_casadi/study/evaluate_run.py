"""A finished run's global policy on held-out initial-state distributions (``emgps evaluate``, SPEC §10)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from ..config import task_from_dict
from ..errors import check_at_least, check_nonnegative
from ..files import write_json
from ..learning_loop.run_folder import finished_run
from ..policy import GaussianMLPPolicy, for_condition
from ..tasks import system_of
from ..evaluation.protocol import evaluate_policy, make_test_set, reference_evaluations


@dataclass(frozen=True)
class RunEvaluation:
    """What :func:`evaluate_run` measured and where it wrote it."""

    out: Path
    """The JSON file written."""
    result: dict
    """Its content: the run, the noise, the test set, and the summaries of the policy and of the yardsticks."""
    reference_names: dict
    """What the task's system calls its two yardsticks (:attr:`~emgps_casadi.tasks.System.reference_names`)."""

    def summary_lines(self) -> list[str]:
        """Success, cost quartiles and final distance of the policy and the two yardsticks; where they are."""
        names, res = self.reference_names, self.result
        lines = [f"{name:>20}: success {s['success']}/{s['n_experiments']}, cost median {s['cost_median']:.4g} "
                 f"[{s['cost_q1']:.4g}, {s['cost_q3']:.4g}], final distance {s['final_distance_mean']:.3g}"
                 for name, s in (("global policy", res["policy"]), (names["oracle"], res["reference"]["oracle"]),
                                 (names["lqr"], res["reference"]["lqr"]))]
        return lines + [f"written to {self.out}"]


def evaluate_run(run_dir: str | Path, *, n_dists: int, n_rollouts: int, test_seed: int, test_spread: float,
                 noise: float | None = None, out: str | Path | None = None) -> RunEvaluation:
    """Run the learned policy ``N(μ^L(x̃), Σ^L_k)`` of the finished run in ``run_dir`` on ``n_dists`` test
    initial-state distributions drawn around the training starts (:func:`make_test_set`), ``n_rollouts``
    each, on the true noisy system (measurement-noise variance ``noise``, default the run's task), beside
    the exact-model optimum and the noise-blind LQR on the same test set; write the aggregates to ``out``
    (default ``run_dir/evaluation.json``)."""
    run = Path(run_dir)
    hist = finished_run(run, "run_dir", needs=("policy.pt",), what="run with a policy")
    check_at_least("n_dists", n_dists, 1)
    check_at_least("n_rollouts", n_rollouts, 2)
    check_nonnegative("test_spread", test_spread)
    check_nonnegative("noise", noise, allow_none=True)  # None: the run's task's
    task = task_from_dict(hist["task"])
    if noise is not None:
        task = task.replace(noise__variance=noise)
    policy = GaussianMLPPolicy.load(run / "policy.pt")
    test_set = make_test_set(task, n_dists, test_spread, test_seed)
    seen = system_of(test_set.task(task))  # the policy sees each test distribution's input (SPEC §12)
    ev = evaluate_policy(task, [for_condition(policy, seen.policy_input(j)) for j in range(test_set.n_dists)], test_set,
                         n_rollouts, seed=test_seed)
    refs = reference_evaluations(task, test_set, n_rollouts, seed=test_seed)
    result = {"run": str(run), "algorithm": hist.get("algorithm"), "measurement_variance": task.noise.variance,
              "test_set": test_set.to_dict(), "n_rollouts": n_rollouts, "policy": ev.summary(),
              "reference": {name: r.summary() for name, r in refs.items()}}
    out = Path(out) if out else run / "evaluation.json"
    write_json(out, result)
    return RunEvaluation(out, result, seen.reference_names)
