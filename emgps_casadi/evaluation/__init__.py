"""Evaluation: the success test, the exact-model yardsticks and figures (SPEC §10)."""

from ..dynamics.exact import exact_model
from ..metrics import SuccessTest, final_distance, success, summarize
from ..trajopt.reference import exact_model_optimum, expected_cost, noise_blind_lqr

__all__ = ["SuccessTest", "exact_model", "exact_model_optimum", "expected_cost", "final_distance",
           "noise_blind_lqr", "success", "summarize"]
