"""EM-GPS (Problem II, SPEC §9): EM on the local controllers a baseline hands over, and the guided step.

From a baseline's final local controllers ``θ^{0,c}``, ``I`` iterations of the real EM loop per
condition (sample, refit the dynamics with the true states latent, E-step, M-step, covariance
update: :func:`~emgps_casadi.em.loop.run_em_loop` with EM's default step rule), then after every
EM iteration one fit of the global policy on the guiding samples of all iterations so far
(accumulated, precision-weighted; ``Σ^L`` by eq. 22 from the latest controllers). This gives
EM-GPS:PI, EM-GPS:iLQG and EM-GPS:MD from GPS:PI, GPS:iLQG and GPS:MD.

**[fill]** The pairs of iteration ``i`` are the measured states of its rollouts labelled by
``θ^{i+1}``, the controller EM made from them (GPS's S-step labels its samples by the new local
controller too). SPEC §9 labels them by ``θ^i``, which would leave the last EM step out of the
policy. The rollouts are the explorer's (``θ^i`` with its covariance raised to the dynamics
fit's exploration variance), whose states cover a little more than ``θ^i``'s own.

The global policy sees ``x̃`` only, as in the paper, unless ``PolicySettings.step_input`` gives
it ``k / K`` as well. After every iteration it is measured on fresh rollouts of the true system
beside the local controllers (the EM loop's own evaluation), so the study can show what the
policy keeps of what EM gained.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple, Sequence

import numpy as np

from ..config import Task, to_dict
from ..controllers import LinearGaussianController, load_controllers, save_controllers
from ..dynamics import DynamicsSettings
from ..em import EMSettings, EMTrajectoryOptimizer
from ..em.loop import LoopRecord
from ..learning_loop import check_iterations, evaluate_controller, run_folder
from ..compiled_kernels import kernel_report
from ..files import package_versions, write_json
from ..policy import (GaussianMLPPolicy, PolicyLearner, PolicySettings, for_condition, targets_from_controllers,
                      with_condition_inputs)
from ..rollouts import Trajectories
from ..errors import UsageError
from ..settings import Settings
from ..evaluation.fresh_rollouts import EVALUATION_ROLLOUTS

EMGPS_ALGORITHMS = {"emgps-pi": "gps-pi", "emgps-ilqg": "gps-ilqg", "emgps-md": "gps-md"}
"""Each EM-GPS variant and the baseline whose controllers it starts from."""


def _guided_policy() -> PolicySettings:
    # SPEC §9: the pairs of every EM iteration are kept, Σ^L by eq. 22; one thread: the network is tiny
    return PolicySettings(accumulate=True, covariance_rule="paper", num_threads=1)


@dataclass(frozen=True)
class EMGPSSettings(Settings):
    """Settings of :func:`run_emgps`."""

    KIND = "EM-GPS setting"

    em: EMSettings | None = field(default=None, metadata={"settings": EMSettings})
    """EM's settings, used as given; ``None``: the task's system's own
    (:meth:`EMSettings.for_task`: the Newton-accelerated step, SPEC §7b, with the system's
    ``em_defaults``). :meth:`EMSettings.paper` for the paper's iteration. Its ``seed`` is replaced
    by :attr:`seed`."""
    dynamics_method: str = "latent-ipopt"
    """EM's identification (SPEC §2.5: the true states latent)."""
    policy: PolicySettings = field(default_factory=_guided_policy)
    evaluation_rollouts: int = EVALUATION_ROLLOUTS
    """Fresh rollouts per condition that measure the global policy after every EM iteration."""
    seed: int = 0

    def __post_init__(self):
        if not (self.em is None or isinstance(self.em, EMSettings)) or not isinstance(self.policy, PolicySettings):
            raise UsageError("em and policy must be EMSettings (or None: the task's own) and PolicySettings")
        if isinstance(self.evaluation_rollouts, bool) or int(self.evaluation_rollouts) != self.evaluation_rollouts \
                or self.evaluation_rollouts < 2:
            raise UsageError(f"evaluation_rollouts: expected an integer of at least 2, got {self.evaluation_rollouts!r}")


class EMGPSResult(NamedTuple):
    controllers: list[LinearGaussianController]
    """The local controllers after the last EM iteration, one per condition."""
    policy: GaussianMLPPolicy
    em_records: list[LoopRecord]
    """The EM loop's records (the local controllers' true cost, success, log-likelihoods per iteration)."""
    policy_records: list[dict]
    """Per EM iteration and condition: the global policy's true cost, success and distance, and its fit."""


def run_emgps(
    env,
    controllers0,
    settings: EMGPSSettings | None = None,
    iterations: int | None = None,
    conditions: Sequence[int] | None = None,
    out_dir=None,
    progress: bool = False,
) -> EMGPSResult:
    """Run EM-GPS on ``env`` from ``controllers0`` (see the module docstring).

    Parameters
    ----------
    env : PointMass (the true, noisily measured system), or a Task to build one of
    controllers0 : the baseline's final local controller(s), one per condition
    settings : EMGPSSettings
    iterations : EM iterations ``I`` (default: the task's ``iterations``)
    conditions : condition indices (default: all of the task's)
    out_dir : folder for ``history.json``, ``controllers.npz``, ``policy.pt`` and the EM loop's
        files (``em/``, resumable); ``None``: nothing is written, the guided step takes its pairs from
        the EM loop in memory
    """
    from ..tasks import system_of

    s = EMGPSSettings() if settings is None else settings
    if isinstance(env, Task):
        env = system_of(env).make_env()
    task = env.unwrapped.task
    iterations = check_iterations(task.iterations if iterations is None else iterations)
    conditions = run_folder.check_conditions(conditions, len(task.conditions))
    dyn = DynamicsSettings.for_task(task, method=s.dynamics_method)
    system = system_of(task)
    inputs = {c: system.policy_input(c) for c in conditions}  # what the policy sees from each (SPEC §12)
    em_settings = (EMSettings.for_task(task) if s.em is None else s.em).replace(seed=s.seed)
    s = s.replace(em=em_settings)  # the history records the EM settings that ran
    optimizer = EMTrajectoryOptimizer(system.cost(conditions[0]), em_settings, cost_channel=dyn.cost_channel,
                                      tested_action=system.tested_action())
    out = None if out_dir is None else Path(out_dir)
    em_dir = None if out is None else out / "em"
    # the guided step's pairs, in memory: θ^{i+1} and the rollouts it was fitted on (a resumed run
    # reads those of the iterations it does not run again from the EM loop's folder)
    pairs: dict[int, tuple] = {}
    t0 = time.perf_counter()
    controllers, em_records = optimizer.run(env, controllers0, iterations, dynamics_settings=dyn,
                                            conditions=conditions, out_dir=em_dir, progress=progress,
                                            on_iteration=lambda i, ctls, trajs: pairs.__setitem__(i, (ctls, trajs)))
    em_seconds = time.perf_counter() - t0
    for i in range(iterations):
        if i not in pairs:
            pairs[i] = (load_controllers(em_dir / f"controllers_it{i + 1:02d}.npz"),
                        {c: Trajectories.load(run_folder.rollout_file(em_dir, i, c)) for c in conditions})
    # the guided step, once per EM iteration, on the pairs of every iteration so far (SPEC §9)
    learner = PolicyLearner(task.horizon, s.policy)
    seeds = np.random.SeedSequence([s.seed, 1]).generate_state(iterations * len(conditions))
    policy_records = []
    steps = run_folder.iterations_to_run(0, iterations, progress, "EM-GPS policy")
    for i in steps:
        labels, samples = pairs[i]
        batch = Trajectories.concatenate([samples[c] for c in conditions])
        learner.fit(*with_condition_inputs(targets_from_controllers(batch, dict(zip(conditions, labels))), inputs))
        fit = learner.history_[-1]._asdict()
        for j, c in enumerate(conditions):
            ev = evaluate_controller(env, for_condition(learner.policy_, inputs[c]), c, s.evaluation_rollouts,
                                     int(seeds[i * len(conditions) + j]))
            policy_records.append({"iteration": i + 1, "condition": c, **ev,
                                   "learning_samples": int(fit["n_samples"]), "fit": fit})
    if out is not None:
        save_controllers(out / "controllers.npz", controllers)
        learner.policy_.save(out / "policy.pt")
        write_json(out / "history.json", {
            "algorithm": "emgps", "settings": s.to_dict(), "task": to_dict(task), "conditions": conditions,
            "versions": package_versions(), "kernels": kernel_report(),
            "iterations": iterations, "completed_iterations": iterations, "em_seconds": em_seconds,
            "em_records": [r.__dict__ for r in em_records], "policy_records": policy_records})
    return EMGPSResult(controllers, learner.policy_, em_records, policy_records)
