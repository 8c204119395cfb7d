"""Evaluation, all of SPEC §10: the success test and its exact probability, the yardsticks (the
exact-model optimum and noise-blind LQR; the Reacher's iLQG on the simulator's derivatives), the
evaluation on fresh rollouts, the test protocol and the figures.

It sits beside the task protocol, below the learners: a task names its success test and
yardsticks from here, and every loop evaluates through it. The names below load their module on
first use, so a task importing :mod:`.success_test` does not pull in the protocol (which imports
the tasks back).
"""

from importlib import import_module

_EXPORTS = {
    "SuccessTest": "success_test", "final_distance": "success_test", "success": "success_test",
    "summarize": "success_test",
    "exact_model_optimum": "yardsticks", "expected_cost": "yardsticks", "noise_blind_lqr": "yardsticks",
    "EVALUATION_ROLLOUTS": "fresh_rollouts", "evaluate_controller": "fresh_rollouts",
    "Evaluation": "protocol", "TestSet": "protocol", "evaluate_policy": "protocol", "make_test_set": "protocol",
    "per_rollout_action_variance": "protocol", "reference_evaluations": "protocol",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name):
    if name in _EXPORTS:
        value = getattr(import_module(f".{_EXPORTS[name]}", __name__), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__():
    return sorted(list(globals()) + __all__)
