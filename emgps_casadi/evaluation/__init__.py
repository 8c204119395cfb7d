"""Evaluation: the success test, the exact-model yardsticks, the test protocol and figures (SPEC §10)."""

from ..dynamics.exact import exact_model
from ..metrics import SuccessTest, final_distance, success, summarize
from ..trajopt.reference import exact_model_optimum, expected_cost, noise_blind_lqr
from .protocol import (
    Evaluation, TestSet, evaluate_policy, make_test_set, per_rollout_action_variance, reference_evaluations,
)

__all__ = ["Evaluation", "SuccessTest", "TestSet", "evaluate_policy", "exact_model", "exact_model_optimum",
           "expected_cost", "final_distance", "make_test_set", "noise_blind_lqr", "per_rollout_action_variance",
           "reference_evaluations", "success", "summarize"]
