"""The task protocol (SPEC §12): what a learning loop may ask of a system, and its implementations.

``system_of(task)`` returns the :class:`System` a task names (``task.system``, a task file's
``system = "..."``); ``register_system`` adds a system of one's own, and
:class:`GymnasiumSystem` (with :class:`MeasuredEnv`) makes one of any gymnasium environment. The
point mass is imported here; the Reacher (MuJoCo, CasADi) on first use.
"""

from .protocol import (INITIAL_CONTROLLERS, System, exact_linear_model, register_system, system_class, system_names,
                       system_of)
from .pointmass import PointMassSystem
from .gymnasium_system import GymnasiumSystem, MeasuredEnv, StateSuccessTest, mujoco_get_state, mujoco_set_state

__all__ = ["GymnasiumSystem", "INITIAL_CONTROLLERS", "MeasuredEnv", "PointMassSystem", "StateSuccessTest", "System",
           "exact_linear_model", "mujoco_get_state", "mujoco_set_state", "register_system", "system_class",
           "system_names", "system_of"]
