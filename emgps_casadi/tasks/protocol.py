"""What a learning loop may ask of a system: the task protocol (SPEC §12).

The learners (EM, the GPS baselines, the policy) see only measurements, costs and a task's
dimensions; everything that names a particular system goes through a :class:`System`: the
environment that is sampled, the controllers a run may start from, the success test, and the
yardsticks. A task file names its system (``system = "pointmass"``); :func:`system_of` returns the
registered implementation for a task, and :func:`register_system` adds one.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import ClassVar

import numpy as np

from ..controllers import LinearGaussianController
from ..errors import UsageError

INITIAL_CONTROLLERS = ("zero", "drift", "lqr")
"""The starting controllers every system offers by name: ``"zero"`` (zero mean, GPS's ``init_pd``
with no gains), ``"drift"`` (the system's weak open-loop start) and ``"lqr"`` (the noise-blind
LQR on the exact model, for systems that have one)."""


class System(ABC):
    """One system behind the task protocol; built from a task with :func:`system_of`.

    Subclasses set :attr:`name` and implement the abstract methods; :meth:`exact_linear_model`
    is optional (the yardsticks of SPEC §10 need it).
    """

    name: ClassVar[str]

    def __init__(self, task):
        self.task = task

    @property
    def nx(self) -> int:
        return int(self.task.nx)

    @property
    def nu(self) -> int:
        return int(self.task.nu)

    @property
    def horizon(self) -> int:
        return int(self.task.horizon)

    @property
    def conditions(self) -> range:
        """The indices of the training conditions."""
        return range(len(self.task.conditions))

    @abstractmethod
    def make_env(self):
        """Return the true, noisily measured system as a gymnasium environment (``reset`` takes ``options={"condition": c}``)."""

    @abstractmethod
    def success_test(self):
        """Return the task's success test: ``passes(traj)`` [N] bool and ``distance(traj)`` [N] (the
        true distance to the target at the tested state), e.g. :class:`~emgps_casadi.metrics.SuccessTest`."""

    @abstractmethod
    def drift_controller(self, variance: float) -> LinearGaussianController:
        """Return the system's weak open-loop start: no feedback, a feed-forward towards the target."""

    def exact_linear_model(self) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """Return ``(A, B, c)`` of ``x' = A x + B u + c`` if the system is exactly linear, else ``None``."""
        return None

    def initial_controller(self, kind: str, variance: float) -> LinearGaussianController:
        """Return the starting controller ``kind`` (one of :data:`INITIAL_CONTROLLERS`) with ``Σ = variance·I``."""
        if kind not in INITIAL_CONTROLLERS:
            raise UsageError(f"initial controller: unknown option {kind!r} (choose one of {', '.join(INITIAL_CONTROLLERS)})")
        if not (np.isfinite(variance) and variance > 0):
            raise UsageError(f"variance: must be positive, got {variance!r}")
        if kind == "zero":
            return LinearGaussianController.constant(self.horizon, self.nx, self.nu, variance=variance)
        if kind == "drift":
            return self.drift_controller(variance)
        model = self.exact_linear_model()
        if model is None:
            raise UsageError(f"initial controller 'lqr': the {self.name} system has no exact linear model")
        from ..trajopt import finite_horizon_lqr

        A, B, c = model
        return finite_horizon_lqr(A, B, c, self.task.make_cost(), self.horizon, variance=variance)


_SYSTEMS: dict[str, type[System]] = {}


def register_system(cls: type[System]) -> type[System]:
    """Register a :class:`System` subclass under its ``name`` (usable as a class decorator)."""
    if not (isinstance(cls, type) and issubclass(cls, System)) or not isinstance(getattr(cls, "name", None), str):
        raise UsageError(f"register_system: expected a System subclass with a name, got {cls!r}")
    _SYSTEMS[cls.name] = cls
    return cls


def system_names() -> tuple[str, ...]:
    """Return the names of the registered systems."""
    return tuple(sorted(_SYSTEMS))


def system_of(task) -> System:
    """Return the :class:`System` that ``task.system`` names, built for ``task``."""
    name = getattr(task, "system", None)
    if name not in _SYSTEMS:
        raise UsageError(f"system: unknown system {name!r} (known: {', '.join(system_names())})")
    return _SYSTEMS[name](task)


def exact_linear_model(task) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Return the exact ``(A, B, c)`` of ``task``'s system, for the yardsticks that need one (SPEC §10).

    Raises :class:`~emgps_casadi.errors.UsageError` naming the system when it has none.
    """
    system = system_of(task)
    model = system.exact_linear_model()
    if model is None:
        raise UsageError(f"the {system.name} system of task {task.name!r} has no exact linear model "
                         "(the exact-model optimum and the noise-blind LQR need one)")
    return model
