"""The task protocol (SPEC §12): what a learning loop may ask of a system, and its implementations.

``system_of(task)`` returns the :class:`System` a task names (``task.system``, a task file's
``system = "..."``); ``register_system`` adds a system of one's own. The point mass is imported
here; the Reacher (MuJoCo, CasADi) on first use.
"""

from .protocol import (INITIAL_CONTROLLERS, System, exact_linear_model, register_system, system_class, system_names,
                       system_of)
from .pointmass import PointMassSystem

__all__ = ["INITIAL_CONTROLLERS", "PointMassSystem", "System", "exact_linear_model", "register_system", "system_class",
           "system_names", "system_of"]
