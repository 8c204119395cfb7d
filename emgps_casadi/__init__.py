"""emgps-casadi: EM-based Guided Policy Search with symbolic CasADi inference.

The package follows the pipeline: ``envs`` (the point mass) → ``rollouts`` → ``dynamics``
(fitting time-varying linear-Gaussian models) → ``inference`` (closed loop, Kalman filter and
RTS smoother, numeric and symbolic) → ``em`` (the EM trajectory optimizer) → ``policy``
(the neural-network global policy). ``config``, ``controllers`` and ``costs`` are the shared
vocabulary at the bottom.
"""

from .controllers import LinearGaussianController, theta_step_layout
from .costs import QuadraticCost
from .rollouts import Trajectories, sample_rollouts

__version__ = "0.1.0"

__all__ = [
    "LinearGaussianController",
    "QuadraticCost",
    "Trajectories",
    "sample_rollouts",
    "theta_step_layout",
    "__version__",
]
