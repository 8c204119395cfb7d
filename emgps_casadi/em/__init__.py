"""EM trajectory optimisation of local controllers (Problem I, SPEC §5–7)."""

from .closed_form import action_moments, ecm_gains, state_action_mstep
from .cost_to_go import predicted_cost_to_go
from .information import information_update
from .mstep import mstep_solver
from .observations import make_observations, quadratic_pseudo_model
from .loop import LoopRecord, evaluate_controller, load_controllers, run_em_loop
from .optimizer import EMHistory, EMIteration, EMTrajectoryOptimizer
from .settings import COVARIANCE_UPDATES, LATENTS, OBSERVATION_MODES, EMSettings

__all__ = [
    "COVARIANCE_UPDATES",
    "EMHistory",
    "EMIteration",
    "EMSettings",
    "EMTrajectoryOptimizer",
    "LATENTS",
    "LoopRecord",
    "OBSERVATION_MODES",
    "action_moments",
    "ecm_gains",
    "evaluate_controller",
    "load_controllers",
    "run_em_loop",
    "information_update",
    "make_observations",
    "mstep_solver",
    "predicted_cost_to_go",
    "quadratic_pseudo_model",
    "state_action_mstep",
]
