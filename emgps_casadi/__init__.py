"""emgps-casadi: EM-based Guided Policy Search with symbolic CasADi inference.

The package follows the pipeline: ``envs`` (the point mass) → ``rollouts`` → ``dynamics``
(fitting time-varying linear-Gaussian models) → ``inference`` (closed loop, Kalman filter and
RTS smoother, numeric and symbolic) → ``em`` (the EM trajectory optimizer) → ``policy``
(the neural-network global policy). ``config``, ``controllers``, ``costs``, ``numerics`` and
``files`` are the shared vocabulary at the bottom.

Importing the package registers the gymnasium environment ``emgps/PointMass-v0``; it imports
neither casadi nor torch (the stages that need them import them).
"""

from .config import ConfigError, Task, UsageError, load_task
from .controllers import LinearGaussianController, theta_step_layout
from .costs import QuadraticCost
from .envs import ENV_ID, PointMass
from .errors import NumericalError
from .rollouts import Trajectories, sample_rollouts

__version__ = "0.1.0"

__all__ = [
    "ConfigError",
    "ENV_ID",
    "LinearGaussianController",
    "NumericalError",
    "PointMass",
    "QuadraticCost",
    "Task",
    "Trajectories",
    "UsageError",
    "load_task",
    "sample_rollouts",
    "theta_step_layout",
    "__version__",
]
