"""The skeleton every learning loop plugs its step into: resume, seeds, buffers, evaluation (SPEC §5–10)."""

from ..evaluation.fresh_rollouts import EVALUATION_KEYS, evaluate_controller, reference_costs
from .skeleton import LoopStep, as_saved, check_iterations, in_condition, run_loop

__all__ = ["EVALUATION_KEYS", "LoopStep", "as_saved", "check_iterations", "evaluate_controller", "in_condition",
           "reference_costs", "run_loop"]
