"""The problems the benchmark times: the study's point mass, sampled, fitted and set up for EM.

Every figure of ``emgps bench`` is measured on what the study really computes: rollouts of the
true (noisily measured) point mass under the noise-blind LQR with the fit's exploration, the
noise-aware dynamics fit of EM-GPS, and EM's observation problem on that model.
"""

from __future__ import annotations

from functools import lru_cache
from typing import NamedTuple

import numpy as np

from ..config import Task, load_task
from ..controllers import LinearGaussianController, with_exploration
from ..dynamics import DynamicsFitter, DynamicsSettings, cost_channel_values
from ..em import EMSettings, EMTrajectoryOptimizer
from ..em.observations import ObservationProblem
from ..tasks import system_of
from ..inference import TVLGModel
from ..rollouts import Trajectories, sample_rollouts
from ..study.reproduce import DEFAULT_TASK


class EMProblem(NamedTuple):
    """One condition's EM iteration as the loop sets it up."""

    task: Task
    env: object
    controller: LinearGaussianController
    """``θ^i``: the noise-blind LQR of the exact model with the dynamics fit's exploration."""
    trajectories: Trajectories
    dynamics: DynamicsSettings
    model: TVLGModel
    y: np.ndarray
    """[N, K, 1] the rollouts' cost channel."""
    optimizer: EMTrajectoryOptimizer
    problem: ObservationProblem


def default_task(horizon: int | None = None) -> Task:
    """Return the study's task (``models/pointmass.toml``), with another horizon if asked."""
    task = load_task(DEFAULT_TASK) if DEFAULT_TASK.is_file() else Task()
    return task if horizon is None else task.replace(horizon=int(horizon))


@lru_cache(maxsize=16)
def _sampled(K: int, N: int, seed: int):
    task = default_task(K)
    system = system_of(task)
    env = system.make_env()
    dyn = DynamicsSettings.for_task(task, method="latent-ipopt")
    lqr = system.initial_controller("lqr", 1.0)
    ctl = with_exploration(lqr, dyn.exploration_variance)
    traj = sample_rollouts(env, ctl, [0], N, seed=seed)
    model = DynamicsFitter(dyn).fit(traj).model_
    return task, env, ctl, traj, dyn, model


def em_problem(K: int = 30, N: int = 10, seed: int = 0, settings: EMSettings | None = None) -> EMProblem:
    """Return condition 0's EM problem at horizon ``K`` from ``N`` rollouts (the study's fit; cached per K, N, seed)."""
    task, env, ctl, traj, dyn, model = _sampled(int(K), int(N), int(seed))
    y = cost_channel_values(traj.costs, dyn.cost_channel, dyn.cost_scale)[:, :, None]
    optimizer = EMTrajectoryOptimizer(env.unwrapped.cost, EMSettings() if settings is None else settings,
                                      cost_channel=dyn.cost_channel)
    return EMProblem(task, env, ctl, traj, dyn, model, y, optimizer, optimizer.problem(model, y))
