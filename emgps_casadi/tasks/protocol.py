"""What a learning loop may ask of a system: the task protocol (SPEC §12).

The learners (EM, the GPS baselines, the policy) see only measurements, costs and a task's
dimensions; everything that names a particular system goes through a :class:`System`: the
environment that is sampled, each condition's cost (with its local quadratic expansion), the
controllers a run may start from, the success test, and the yardsticks. A task file names its
system (``system = "pointmass"``); :func:`system_of` returns the registered implementation for
a task, and :func:`register_system` adds one (and its task-file schema,
:func:`emgps_casadi.config.register_task_schema`). The built-in systems that need heavy
libraries (the Reacher: MuJoCo, CasADi) are imported on first use.
"""

from __future__ import annotations

import importlib
from abc import ABC, abstractmethod
from typing import ClassVar

import numpy as np

from ..config import TaskSchema, register_task_schema, task_schema
from ..controllers import LinearGaussianController
from ..errors import UsageError, check_positive
from .policy_input import AppendTarget

INITIAL_CONTROLLERS = ("zero", "drift", "lqr")
"""The starting controllers every system offers by name: ``"zero"`` (zero mean, GPS's ``init_pd``
with no gains), ``"drift"`` (the system's weak open-loop start) and ``"lqr"`` (the noise-blind
LQR on the exact model, for systems that have one)."""


class System(ABC):
    """One system behind the task protocol; built from a task with :func:`system_of`.

    Subclasses set :attr:`name`, :attr:`nx`, :attr:`nu` and implement the abstract methods;
    :meth:`exact_linear_model` and :meth:`reference_costs` are optional (the yardsticks of
    SPEC §10, §12).
    """

    name: ClassVar[str]
    nx: ClassVar[int]
    nu: ClassVar[int]
    reference_names: ClassVar[dict] = {"oracle": "exact-model optimum", "lqr": "noise-blind LQR"}
    """What the yardsticks of :meth:`reference_costs` are called in reports."""
    em_defaults: ClassVar[dict] = {}
    """EM settings this system changes from the defaults (:meth:`emgps_casadi.em.EMSettings.for_task`)."""
    dynamics_defaults: ClassVar[dict] = {}
    """Dynamics-fit settings this system changes (:meth:`emgps_casadi.dynamics.DynamicsSettings.for_task`)."""
    gps_defaults: ClassVar[dict] = {}
    """GPS settings left unset that this system fills before the algorithm's defaults
    (``initialisation``, ``initial_variance``, ``rollouts_per_condition``; :func:`emgps_casadi.gps.loop.resolved`)."""
    study_defaults: ClassVar[dict] = {}
    """The reproduction study's settings this system changes (:meth:`emgps_casadi.study.StudyConfig.for_task`)."""
    quick_study: ClassVar[dict] = {}
    """The same for the quick study (``emgps reproduce --quick``)."""
    initial_variance: ClassVar[float] = 0.5
    """The variance of EM's starting controller when a command does not say (``emgps em --variance``)."""

    def __init__(self, task):
        self.task = task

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
    def cost(self, condition: int):
        """Return the cost of ``condition``: ``stage_costs(states, actions)`` and ``expand(X̄, Ū)``
        (:class:`~emgps_casadi.costs.QuadraticCost`, :class:`~emgps_casadi.casadi_cost.CasadiCost`)."""

    def target(self, condition: int) -> np.ndarray | None:
        """Return the target of ``condition`` where the task has one (its cost and :meth:`policy_input` use it), else ``None``."""
        t = self.task.conditions[condition].target
        return None if t is None else np.asarray(t, dtype=float)

    def policy_input(self, condition: int):
        """Return what the global policy sees from ``condition``: a function of the measurements
        ``[..., nx] -> [..., n_in]`` (:class:`~.policy_input.PolicyInput`), or ``None`` for ``x̃`` alone.

        By default ``[x̃; t_c]`` (:class:`~.policy_input.AppendTarget`) where the conditions have
        targets, ``None`` where they have none (SPEC §12). A task may give target-relative features
        instead (Reacher: the fingertip relative to the target, as GPS's end-effector points).
        """
        t = self.target(condition)
        return None if t is None else AppendTarget(t)

    def reference_costs(self, condition: int) -> dict | None:
        """Return the yardsticks' expected costs from ``condition``, ``{"oracle": …, "lqr": …}`` (SPEC §10, §12), or ``None``.

        By default the exact-model optimum and the noise-blind LQR of SPEC §10, for a system with
        an exact linear model.
        """
        if self.exact_linear_model() is None:
            return None
        from ..evaluation.yardsticks import exact_model_optimum, noise_blind_lqr

        return {"oracle": exact_model_optimum(self.task, condition).expected_cost,
                "lqr": noise_blind_lqr(self.task, condition).expected_cost}

    def yardstick_controllers(self, condition: int, controller_variance: float = 1e-4) -> dict:
        """Return the yardsticks' controllers from ``condition``, ``{"oracle": …, "lqr": …}``, to evaluate like a policy.

        By default the exact-model optimum and the noise-blind LQR (SPEC §10); a system without
        an exact linear model must say its own or has none (:class:`~emgps_casadi.errors.UsageError`).
        """
        if self.exact_linear_model() is None:
            raise UsageError(f"the {self.name} system has no exact linear model and no yardsticks of its own")
        from ..evaluation.yardsticks import exact_model_optimum, noise_blind_lqr

        return {"oracle": exact_model_optimum(self.task, condition, controller_variance).controller,
                "lqr": noise_blind_lqr(self.task, condition, controller_variance).controller}

    @abstractmethod
    def success_test(self):
        """Return the task's success test: ``passes(traj)`` [N] bool and ``distance(traj)`` [N] (the
        true distance to the target at the tested state), e.g. :class:`~emgps_casadi.evaluation.success_test.SuccessTest`."""

    def tested_action(self):
        """Return the :class:`~emgps_casadi.costs.TestedAction` the success test looks at, or ``None``
        when its test names no action (what EM's ``tested_action_weight`` penalises)."""
        test = self.success_test()
        return test.tested_action(self.horizon, self.nu) if hasattr(test, "tested_action") else None

    @abstractmethod
    def drift_controller(self, variance: float, condition: int | None = None) -> LinearGaussianController:
        """Return the system's weak start towards the target (of ``condition``, where targets differ per condition)."""

    def exact_linear_model(self) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """Return ``(A, B, c)`` of ``x' = A x + B u + c`` if the system is exactly linear, else ``None``."""
        return None

    def success_probability(self, controller: LinearGaussianController, condition: int) -> float | None:
        """Return the exact probability that ``controller`` passes the success test from ``condition``
        (:mod:`emgps_casadi.evaluation.success_probability`), or ``None``.

        By default for a system with an exact linear model and the paper's two-ellipse test
        (:class:`~emgps_casadi.evaluation.success_test.SuccessTest`): a variance-free number beside the Monte-Carlo count.
        """
        model, test = self.exact_linear_model(), self.success_test()
        if model is None or not isinstance(controller, LinearGaussianController) \
                or not all(hasattr(test, a) for a in ("position_radii", "action_radii")):
            return None
        from ..evaluation.success_probability import ellipse_pair_probability, success_test_moments
        from ..evaluation.yardsticks import initial_state_moments, measurement_variances

        m1, P1 = initial_state_moments(self.task, condition)
        mean, cov = success_test_moments(*model, controller, m1, P1, measurement_variances(self.task, controller.nx))
        return ellipse_pair_probability(mean, cov, test.position_center, test.position_radii, test.action_center,
                                        test.action_radii)

    def initial_controller(self, kind: str, variance: float, condition: int | None = None) -> LinearGaussianController:
        """Return the starting controller ``kind`` (one of :data:`INITIAL_CONTROLLERS`) with ``Σ = variance·I``.

        ``condition`` picks its target where the conditions' targets differ (``"drift"``).
        """
        if kind not in INITIAL_CONTROLLERS:
            raise UsageError(f"initial controller: unknown option {kind!r} (choose one of {', '.join(INITIAL_CONTROLLERS)})")
        check_positive("variance", variance)
        if kind == "zero":
            return LinearGaussianController.constant(self.horizon, self.nx, self.nu, variance=variance)
        if kind == "drift":
            return self.drift_controller(variance, condition)
        model = self.exact_linear_model()
        if model is None:
            raise UsageError(f"initial controller 'lqr': the {self.name} system has no exact linear model")
        from ..trajopt import finite_horizon_lqr

        A, B, c = model
        return finite_horizon_lqr(A, B, c, self.task.make_cost(), self.horizon, variance=variance)


_SYSTEMS: dict[str, type[System]] = {}
_BUILT_IN = {"reacher": "emgps_casadi.tasks.reacher"}
"""Built-in systems imported on first use (their module registers them)."""


def register_system(cls: type[System]) -> type[System]:
    """Register a :class:`System` subclass under its ``name`` (usable as a class decorator).

    A system whose name has no task-file schema yet gets its parent system's, or one with its
    ``nx, nu`` and no sections, so ``Task(system=name, ...)`` works for it.
    """
    if not (isinstance(cls, type) and issubclass(cls, System)) or not isinstance(getattr(cls, "name", None), str):
        raise UsageError(f"register_system: expected a System subclass with a name, got {cls!r}")
    for attr in ("nx", "nu"):
        v = getattr(cls, attr, None)
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
            raise UsageError(f"register_system: {cls.__name__}.{attr} must be a positive integer, got {v!r}")
    try:
        schema = task_schema(cls.name)
    except UsageError:
        # a parent system's sections where the dimensions agree (a variant of it), else none
        parents = [task_schema(b.name) for b in cls.__mro__[1:]
                   if issubclass(b, System) and getattr(b, "name", None) in _SYSTEMS]
        same = [p for p in parents if (p.nx, p.nu) == (cls.nx, cls.nu)]
        schema = same[0] if same else TaskSchema(nx=int(cls.nx), nu=int(cls.nu))
        register_task_schema(cls.name, schema)
    if (schema.nx, schema.nu) != (cls.nx, cls.nu):
        raise UsageError(f"register_system: {cls.__name__} has (nx, nu) = {(cls.nx, cls.nu)}, its task schema "
                         f"{(schema.nx, schema.nu)}")
    _SYSTEMS[cls.name] = cls
    return cls


def system_names() -> tuple[str, ...]:
    """Return the names of the registered systems (the built-in ones included)."""
    return tuple(sorted(set(_SYSTEMS) | set(_BUILT_IN)))


def system_class(name: str) -> type[System]:
    """Return the :class:`System` class registered as ``name``, importing a built-in one on first use."""
    if name not in _SYSTEMS and name in _BUILT_IN:
        importlib.import_module(_BUILT_IN[name])
    if name not in _SYSTEMS:
        raise UsageError(f"system: unknown system {name!r} (known: {', '.join(system_names())})")
    return _SYSTEMS[name]


def system_of(task) -> System:
    """Return the :class:`System` that ``task.system`` names, built for ``task``."""
    return system_class(getattr(task, "system", None))(task)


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
