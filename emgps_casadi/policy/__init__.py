"""Policy learning (Problem II, SPEC §9): the neural-network global policy trained from the local controllers.

- :class:`GaussianMLPPolicy` — ``N(μ^L(x̃), Σ^L_k)``, a torch MLP mean and per-step diagonal covariance;
- :class:`PolicyLearner` — the precision-weighted fit (the mean term of the paper's KL, §4.3), with
  its objective in :mod:`.loss`, its optimisers in :mod:`.optimisers`;
- :class:`PolicySettings` and :data:`SCHEDULES` — its hyper-parameters and named training schedules
  (:mod:`.settings`, :mod:`.schedules`);
- :func:`targets_from_controllers` — the training pairs from rollouts of the local controllers;
  :func:`with_condition_inputs` and :class:`ConditionedPolicy` — a policy that sees what its task
  gives it from each condition (its target, as :class:`AppendTarget` or a task's own features; SPEC §12);
- :func:`policy_covariance` — ``Σ^L_k`` by eq. 22 (SPEC §9);
- :func:`theorem1_bound` — both sides of paper Theorem 1.
"""

from .conditioned import AppendTarget, ConditionedPolicy, PolicyInput, as_policy_input, for_condition, with_condition_inputs
from .covariance import COVARIANCE_RULES, policy_covariance, policy_variance_from_precisions
from .learner import FitRecord, PolicyLearner
from .loss import precision_weighted_loss
from .network import GaussianMLPPolicy
from .schedules import SCHEDULES, TrainingSchedule
from .settings import PolicySettings
from .targets import PolicyTargets, targets_from_controllers
from .theorem import Theorem1Bound, theorem1_bound

__all__ = [
    "AppendTarget",
    "COVARIANCE_RULES",
    "ConditionedPolicy",
    "FitRecord",
    "GaussianMLPPolicy",
    "PolicyLearner",
    "PolicyInput",
    "PolicySettings",
    "PolicyTargets",
    "SCHEDULES",
    "Theorem1Bound",
    "as_policy_input",
    "for_condition",
    "with_condition_inputs",
    "TrainingSchedule",
    "policy_covariance",
    "policy_variance_from_precisions",
    "precision_weighted_loss",
    "targets_from_controllers",
    "theorem1_bound",
]
