"""Benchmark the policy-learning schedules on point-mass data (SPEC §9).

Trains the global policy on one EM iteration's worth of pairs — C = 2 conditions × S rollouts
× K = 30 steps of the point mass (``PointMass()`` default task, measured states) under
time-varying linear-Gaussian local controllers — with each schedule from the same initial
weights, and prints wall time, final objective ``J`` (precision-weighted loss + weight decay),
its data term, and the held-out data term on fresh rollouts, side by side with the ratios to
the paper's schedule (4000 epochs × 50 minibatches × 25, Adam lr 1e-3).

The criterion: the default schedule's final ``J`` within 5 % of (or below) the paper's.

    python benchmarks/bench_policy.py            # the full paper schedule (minutes)
    python benchmarks/bench_policy.py --quick    # 5 % of the paper budget, time extrapolated
"""

from __future__ import annotations

import argparse
import os
import platform

import numpy as np
import torch

from emgps_casadi import LinearGaussianController, Trajectories, sample_rollouts
from emgps_casadi.envs import PointMass
from emgps_casadi.policy import (
    PolicyLearner,
    PolicySettings,
    precision_weighted_loss,
    targets_from_controllers,
)


def local_controller(K: int, gain_scale: float, target=(5.0, 20.0), dt=0.05, g=10.0) -> LinearGaussianController:
    """Return a time-varying proportional controller towards ``target`` with a time-varying covariance.

    The gains fall from 4.9 to 0.6 over the horizon (scaled per condition), the range of the
    expected-cost-optimal controller of SPEC §10; the feed-forward term cancels gravity for a
    velocity command (SPEC §1: ``v' = (u + g·dt)(1 - c·dt)``). The exploration covariance
    shrinks from 1 to 0.2 with a correlation of 0.3, as local controllers after a few
    iterations do, so that the precision weighting matters.
    """
    gains = gain_scale * np.linspace(4.9, 0.6, K)
    F = np.zeros((K, 2, 4))
    F[:, 0, 0] = F[:, 1, 1] = -gains
    e = np.stack([gains * target[0], gains * target[1] + g * dt], axis=1)
    d = np.linspace(1.0, 0.2, K)
    cov = np.zeros((K, 2, 2))
    cov[:, 0, 0], cov[:, 1, 1] = d, 0.5 * d
    cov[:, 0, 1] = cov[:, 1, 0] = 0.3 * np.sqrt(0.5) * d
    return LinearGaussianController.from_covariance(F, e, cov)


def point_mass_pairs(n_rollouts: int, seed: int):
    """Return ``(train, test)`` PolicyTargets from ``n_rollouts`` rollouts per condition (test: half as many)."""
    env = PointMass()
    K = env.horizon
    ctrls = [local_controller(K, 1.0), local_controller(K, 1.1)]

    def pairs(n, s):
        tr = Trajectories.concatenate([sample_rollouts(env, ctrls[c], [c], n, seed=s + c) for c in range(2)])
        return targets_from_controllers(tr, ctrls)

    return K, pairs(n_rollouts, seed), pairs(max(1, n_rollouts // 2), seed + 1000)


def run(name: str, settings: PolicySettings, K: int, train, test) -> dict:
    learner = PolicyLearner(K, settings).fit(*train)
    sched = settings.resolved_schedule()
    return dict(
        name=name,
        optimizer=sched.optimizer,
        epochs=learner.n_epochs_,
        steps=learner.n_epochs_ * sched.batches_per_epoch,
        seconds=learner.fit_seconds_,
        J=learner.objective_,
        data=learner.data_loss_,
        test=precision_weighted_loss(learner.policy_, test.states, test.means, test.precisions),
        stopped=learner.history_[-1].stopped_early,
    )


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument(
        "--quick",
        action="store_true",
        help="run the paper schedule for 5 %% of its epochs (200 of 4000) and extrapolate its time",
    )
    ap.add_argument(
        "--paper-epochs",
        type=int,
        default=None,
        help="override the paper schedule's epochs (default 4000, or 200 with --quick)",
    )
    ap.add_argument("--rollouts", type=int, default=10, help="rollouts per condition (paper: S = 10, giving 600 pairs)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the rollouts")
    ap.add_argument("--policy-seed", type=int, default=1, help="seed of the network initialisation and minibatch order")
    ap.add_argument("--threads", type=int, default=1, help="torch threads during training (tiny networks: 1 is fastest)")
    args = ap.parse_args(argv)

    paper_epochs = args.paper_epochs or (200 if args.quick else 4000)
    K, train, test = point_mass_pairs(args.rollouts, args.seed)
    print(f"data: {len(train.states)} training pairs (2 conditions x {args.rollouts} rollouts x K={K}), "
          f"{len(test.states)} held-out")
    cpu = platform.processor() or platform.machine()
    print(f"torch {torch.__version__}, {args.threads} thread(s), {os.cpu_count()} CPUs, {cpu}")

    common = dict(seed=args.policy_seed, num_threads=args.threads)
    # warm-up: the first optimiser construction imports torch's compiler stack (seconds)
    PolicyLearner(K, PolicySettings(epochs=1, batches_per_epoch=1, **common)).fit(*train)

    rows = [
        run("default", PolicySettings(schedule="default", **common), K, train, test),
        run("default, no hold-out", PolicySettings(schedule="default", validation_fraction=0.0, **common), K, train,
            test),
        run("adam-full-batch", PolicySettings(schedule="adam-full-batch", **common), K, train, test),
    ]
    paper = run(
        "paper" if paper_epochs == 4000 else f"paper ({paper_epochs} ep)",
        PolicySettings(schedule="paper", epochs=paper_epochs, **common),
        K,
        train,
        test,
    )
    rows.append(paper)
    full_paper_seconds = paper["seconds"] * 4000 / paper_epochs

    print()
    print(f"{'schedule':<22}{'optimizer':<10}{'epochs':>7}{'steps':>9}{'time [s]':>10}{'J':>10}{'data':>10}"
          f"{'held-out':>10}{'J/J_paper':>11}{'time/paper':>11}")
    for r in rows:
        print(f"{r['name']:<22}{r['optimizer']:<10}{r['epochs']:>7}{r['steps']:>9}{r['seconds']:>10.2f}"
              f"{r['J']:>10.4f}{r['data']:>10.4f}{r['test']:>10.4f}"
              f"{r['J'] / paper['J']:>11.3f}{r['seconds'] / paper['seconds']:>11.4f}")
    print()
    d = rows[0]
    if paper_epochs != 4000:
        print(f"full paper schedule time, EXTRAPOLATED from {paper_epochs} epochs: {full_paper_seconds:.0f} s "
              f"(default is ~{full_paper_seconds / d['seconds']:.0f}x faster); the J ratio above is against the "
              f"reduced budget, not the full one")
    else:
        print(f"default vs paper: J ratio {d['J'] / paper['J']:.3f} (criterion <= 1.05: "
              f"{'met' if d['J'] <= 1.05 * paper['J'] else 'NOT met'}), {paper['seconds'] / d['seconds']:.0f}x faster")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
