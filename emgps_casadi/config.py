"""Task definitions: documented dataclasses loaded from TOML files in ``models/`` (SPEC §1, §12).

A task file names its system and holds the measurement noise, the horizon, the training
conditions (and held-out test conditions), and the sections of its system: the point mass has
``[physics]`` and a quadratic ``[cost]``, the Reacher a ``[cost]`` of its own (SPEC §12). What
sections a system's task file has, and its dimensions, is its :class:`TaskSchema`
(:func:`register_task_schema`; :func:`emgps_casadi.tasks.register_system` registers one for a
system of one's own). :func:`load_task` validates everything and raises :class:`ConfigError` with a
one-line message naming the offending key (``cost.Qx: must be symmetric positive
semidefinite``), so a typo never becomes a silent default. :class:`UsageError`, its base, is
what every user-facing check of the package raises.
"""

from __future__ import annotations

import dataclasses
import json
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .costs import QuadraticCost, check_psd
from .errors import UsageError, finite_array

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - exercised on Python 3.10 only
    import tomli as tomllib


class ConfigError(UsageError):
    """An invalid task file or setting; the message names the key."""


ACTUATIONS = ("velocity", "acceleration")
NOISE_MODES = ("measurement", "initial")


@dataclass(frozen=True)
class PhysicsConfig:
    """Point-mass physics (SPEC §1); defaults reproduce GPS's Box2D point mass with gravity on."""

    dt: float = 0.05
    """Time step in seconds."""
    gravity: tuple[float, float] = (0.0, -10.0)
    """Gravity vector g."""
    damping: float = 0.1
    """Box2D-style linear damping c: the velocity is scaled by (1 - c·dt) each step."""
    actuation: str = "velocity"
    """``"velocity"``: the action sets the velocity (GPS); ``"acceleration"``: a second-order mass."""
    walls: bool = False
    """GPS's walls, px ∈ [-20, 20], py ∈ [0, 40] (collisions break the linear model)."""
    speed_cap: float | None = None
    """Cap on the speed (GPS: 40); ``None`` for no cap."""
    action_limit: float = 1000.0
    """Actions are clipped to ±action_limit (a safety bound far outside the useful range)."""


@dataclass(frozen=True)
class NoiseConfig:
    """Measurement noise ``x̃_k = x_k + ε_k``, ``ε_k ~ N(0, ϖ I)`` (SPEC §1)."""

    variance: float = 0.3
    """ϖ, the noise *variance* (paper: 0.3)."""
    mode: str = "measurement"
    """``"measurement"``: every step is measured with noise; ``"initial"``: the noise perturbs
    the initial true state only and measurements are exact (SPEC §1 [fill])."""


@dataclass(frozen=True)
class CostConfig:
    """Quadratic cost ``Y = (x-x*)ᵀQx(x-x*) + (u-u*)ᵀQu(u-u*)``.

    The task's observation is the paper's ``y = exp(-Y)`` (eq. 4). The cost channel the
    learner models, with its scale β, is a setting of the dynamics fit
    (``DynamicsSettings.cost_channel``, ``cost_scale``; SPEC §1, §6): that is the one β. A task
    file's ``cost.beta`` may only say ``1`` (the paper's transform), see :data:`LEGACY_BETA`.
    """

    x_target: tuple[float, ...] = (5.0, 20.0, 0.0, 0.0)
    u_target: tuple[float, ...] = (0.0, 0.0)
    Qx: tuple[tuple[float, ...], ...] = ((1, 0, 0, 0), (0, 1, 0, 0), (0, 0, 0, 0), (0, 0, 0, 0))
    """State weight (symmetric PSD). Default: positions only (SPEC §1 [fill])."""
    Qu: tuple[tuple[float, ...], ...] = ((5e-5, 0.0), (0.0, 5e-5))
    """Action weight (symmetric PD)."""


@dataclass(frozen=True)
class ReacherCostConfig:
    """The Reacher's cost ``‖p(q) − t‖² + ρ‖u‖²`` per step, ``w_K‖p(q_K) − t‖² + v_K‖q̇_K‖²`` at the end (SPEC §12).

    ``p`` is the fingertip, ``t`` the condition's target; the defaults are SPEC §12's.
    """

    rho: float = 1e-3
    """ρ, the torque weight (positive: ``Quu = 2ρI`` must be PD)."""
    w_K: float = 10.0
    """The final fingertip-distance weight."""
    v_K: float = 1e-3
    """The final joint-velocity weight."""
    hessian: str = "gauss-newton"
    """The expansion's Hessian: ``"gauss-newton"`` (PSD, SPEC §12) or ``"exact"``."""


@dataclass(frozen=True)
class Condition:
    """An initial-state distribution ``x_1 ~ N(mean, cov)``, and the target where a task has one."""

    mean: tuple[float, ...]
    cov: tuple[tuple[float, ...], ...]
    target: tuple[float, ...] | None = None
    """The condition's target (the Reacher's fingertip target, world x, y); ``None`` where the
    task's cost fixes it (the point mass)."""

    def moments(self) -> tuple[np.ndarray, np.ndarray]:
        """Return ``(m_1 [nx], P_1 [nx, nx])``, the mean and covariance of ``x_1`` (SPEC §1, §3).

        ``cov`` is always the full matrix here: :func:`load_task` expands a diagonal.
        """
        return np.array(self.mean, dtype=float), np.array(self.cov, dtype=float)


@dataclass(frozen=True)
class TaskSchema:
    """What a system's task file holds beside the common keys: its dimensions and its sections.

    ``sections`` maps a section name (``"physics"``, ``"cost"``) to a parser ``(table) ->
    dataclass`` that raises :class:`ConfigError` naming the key; a section a system does not
    list is refused in its task file and ``None`` on its :class:`Task`.
    """

    nx: int
    nu: int
    sections: dict = field(default_factory=dict)
    target_size: int = 0
    """Entries of each condition's ``target`` (0: the conditions carry none)."""


_SCHEMAS: dict[str, TaskSchema] = {}


def register_task_schema(system: str, schema: TaskSchema) -> None:
    """Register the task-file schema of ``system`` (done by :func:`emgps_casadi.tasks.register_system`)."""
    if not isinstance(system, str) or not system:
        raise UsageError(f"register_task_schema: expected a system name, got {system!r}")
    for name in ("nx", "nu"):
        v = getattr(schema, name)
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
            raise UsageError(f"register_task_schema: {system}: {name} must be a positive integer, got {v!r}")
    _SCHEMAS[system] = schema


def task_schema(system: str) -> TaskSchema:
    """Return the registered :class:`TaskSchema` of ``system``; ``ConfigError`` naming the known ones otherwise."""
    if system not in _SCHEMAS:
        raise ConfigError(f"system: unknown system {system!r} (known: {', '.join(sorted(_SCHEMAS))})")
    return _SCHEMAS[system]


@dataclass(frozen=True)
class Task:
    """A complete task: its system, noise, horizon, training and test conditions, and the system's sections."""

    name: str = "pointmass"
    system: str = "pointmass"
    """The system behind the task protocol (:func:`emgps_casadi.tasks.system_of`, SPEC §12)."""
    horizon: int = 30
    """K, the number of control steps."""
    iterations: int = 10
    """Iterations of the learning loops (the GPS baselines, EM-GPS) unless a caller says otherwise
    (GPS point-mass examples: 10; the paper's EM: I = 9)."""
    physics: PhysicsConfig | None = field(default_factory=PhysicsConfig)
    """The point mass's physics (``None`` for systems without a ``[physics]`` section)."""
    noise: NoiseConfig = field(default_factory=NoiseConfig)
    cost: Any = field(default_factory=CostConfig)
    """The system's cost section: :class:`CostConfig` (point mass), :class:`ReacherCostConfig`, or ``None``."""
    conditions: tuple[Condition, ...] = (
        Condition(mean=(0.0, 5.0, 0.0, 0.0), cov=tuple(tuple(r) for r in np.diag([0.1, 0.1, 0, 0]))),
        Condition(mean=(2.0, 5.5, 0.0, 0.0), cov=tuple(tuple(r) for r in np.diag([0.1, 0.1, 0, 0]))),
    )
    test_conditions: tuple[Condition, ...] = ()
    """Held-out conditions for the evaluation (SPEC §10, §12), e.g. the Reacher's test targets;
    empty: the evaluation draws its own around the training conditions."""

    @property
    def nx(self) -> int:
        """The state dimension of the task's system (its :class:`TaskSchema`)."""
        return int(task_schema(self.system).nx)

    @property
    def nu(self) -> int:
        """The action dimension of the task's system."""
        return int(task_schema(self.system).nu)

    def make_cost(self) -> QuadraticCost:
        """Return the point mass's :class:`QuadraticCost` (other systems' costs come from their :class:`~emgps_casadi.tasks.System`)."""
        c = self.cost
        if not isinstance(c, CostConfig):
            raise ConfigError(f"make_cost: the {self.system} task {self.name!r} has no quadratic cost section; "
                             "use emgps_casadi.tasks.system_of(task).cost(condition)")
        return QuadraticCost(np.array(c.Qx), np.array(c.Qu), np.array(c.x_target), np.array(c.u_target))

    def initial_moments(self, c: int) -> tuple[np.ndarray, np.ndarray]:
        """Return ``(m_1, P_1)`` of condition ``c`` (:meth:`Condition.moments`)."""
        return self.conditions[c].moments()

    def condition_mean(self, c: int) -> np.ndarray:
        return self.initial_moments(c)[0]

    def condition_cov(self, c: int) -> np.ndarray:
        return self.initial_moments(c)[1]

    def replace(self, **changes) -> "Task":
        """Return a validated copy with top-level fields or ``section__field`` keys replaced.

        ``task.replace(horizon=10, noise__variance=0.03)``.
        """
        data = to_dict(self)
        for key, value in changes.items():
            if "__" in key:
                section, name = key.split("__", 1)
                if section not in data or not isinstance(data[section], dict):
                    raise ConfigError(f"{key}: unknown section {section!r}")
                data[section][name] = value
            else:
                data[key] = value
        return task_from_dict(data)

    def to_json(self) -> str:
        return json.dumps(to_dict(self), indent=2)


def to_dict(task: Task) -> dict:
    """Return the task as plain Python data (round-trips through :func:`task_from_dict`)."""
    return json.loads(json.dumps(dataclasses.asdict(task)))


# -- validation --------------------------------------------------------------------------------


def _number(key: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ConfigError(f"{key}: expected a number, got {type(value).__name__} {value!r}")
    return float(finite_array(key, value, shape=(), error=ConfigError))


def _vector(key: str, value: Any, n: int | None = None) -> tuple[float, ...]:
    if not isinstance(value, (list, tuple)):
        raise ConfigError(f"{key}: expected a list of numbers, got {type(value).__name__}")
    out = tuple(_number(f"{key}[{i}]", v) for i, v in enumerate(value))
    if n is not None and len(out) != n:
        raise ConfigError(f"{key}: expected {n} entries, got {len(out)}")
    return out


def _matrix(key: str, value: Any, n: int) -> tuple[tuple[float, ...], ...]:
    """Accept a full n×n matrix or a length-n diagonal."""
    if isinstance(value, (list, tuple)) and value and all(not isinstance(v, (list, tuple)) for v in value):
        return tuple(tuple(r) for r in np.diag(_vector(key, value, n)))
    if not isinstance(value, (list, tuple)) or len(value) != n:
        raise ConfigError(f"{key}: expected an {n}x{n} matrix or a diagonal of {n} entries")
    return tuple(_vector(f"{key}[{i}]", row, n) for i, row in enumerate(value))


def _check_keys(key: str, data: dict, cls) -> None:
    if not isinstance(data, dict):
        raise ConfigError(f"{key or 'task'}: expected a table, got {type(data).__name__}")
    known = {f.name for f in dataclasses.fields(cls)}
    for name in data:
        if name not in known:
            prefix = f"{key}." if key else ""
            raise ConfigError(f"{prefix}{name}: unknown key (known: {', '.join(sorted(known))})")


def _psd(key: str, M, strict: bool) -> None:
    try:
        check_psd(key, np.array(M), strict=strict)
    except ValueError as err:
        raise ConfigError(f"{key}: {str(err).split(' ', 1)[1]}") from None


def _physics(d: dict) -> PhysicsConfig:
    _check_keys("physics", d, PhysicsConfig)
    p = PhysicsConfig()
    out = {}
    out["dt"] = _number("physics.dt", d.get("dt", p.dt))
    if out["dt"] <= 0:
        raise ConfigError(f"physics.dt: must be positive, got {out['dt']}")
    out["gravity"] = _vector("physics.gravity", d.get("gravity", p.gravity), 2)
    out["damping"] = _number("physics.damping", d.get("damping", p.damping))
    if not 0 <= out["damping"] * out["dt"] < 1:
        raise ConfigError(f"physics.damping: need 0 <= damping*dt < 1, got {out['damping']}")
    act = d.get("actuation", p.actuation)
    if act not in ACTUATIONS:
        raise ConfigError(f"physics.actuation: unknown value {act!r} (choose from {', '.join(ACTUATIONS)})")
    out["actuation"] = act
    walls = d.get("walls", p.walls)
    if not isinstance(walls, bool):
        raise ConfigError(f"physics.walls: expected true or false, got {walls!r}")
    out["walls"] = walls
    cap = d.get("speed_cap", p.speed_cap)
    if cap is not None:
        cap = _number("physics.speed_cap", cap)
        if cap <= 0:
            raise ConfigError(f"physics.speed_cap: must be positive (omit it for no cap), got {cap}")
    out["speed_cap"] = cap
    out["action_limit"] = _number("physics.action_limit", d.get("action_limit", p.action_limit))
    if out["action_limit"] <= 0:
        raise ConfigError(f"physics.action_limit: must be positive, got {out['action_limit']}")
    return PhysicsConfig(**out)


def _noise(d: dict) -> NoiseConfig:
    _check_keys("noise", d, NoiseConfig)
    var = _number("noise.variance", d.get("variance", NoiseConfig.variance))
    if var < 0:
        raise ConfigError(f"noise.variance: must be non-negative, got {var}")
    mode = d.get("mode", NoiseConfig.mode)
    if mode not in NOISE_MODES:
        raise ConfigError(f"noise.mode: unknown value {mode!r} (choose from {', '.join(NOISE_MODES)})")
    return NoiseConfig(variance=var, mode=mode)


LEGACY_BETA = 1.0
"""The only value a task file's ``cost.beta`` may take: the paper's ``exp(-Y)``.

The scale β of the cost channel is ``DynamicsSettings.cost_scale``; any other ``cost.beta``
would be a second β that nothing reads, so it is refused instead of ignored.
"""


def _cost(d: dict, nx: int, nu: int) -> CostConfig:
    d = dict(d) if isinstance(d, dict) else d
    if isinstance(d, dict) and "beta" in d:
        beta = _number("cost.beta", d.pop("beta"))
        if beta != LEGACY_BETA:
            raise ConfigError(
                f"cost.beta: the task's observation is exp(-Y) (paper eq. 4), got {beta}; the cost channel's "
                "scale β is DynamicsSettings.cost_scale"
            )
    _check_keys("cost", d, CostConfig)
    c = CostConfig()
    out = dict(
        x_target=_vector("cost.x_target", d.get("x_target", c.x_target), nx),
        u_target=_vector("cost.u_target", d.get("u_target", c.u_target), nu),
        Qx=_matrix("cost.Qx", d.get("Qx", c.Qx), nx),
        Qu=_matrix("cost.Qu", d.get("Qu", c.Qu), nu),
    )
    _psd("cost.Qx", out["Qx"], strict=False)
    _psd("cost.Qu", out["Qu"], strict=True)
    return CostConfig(**out)


def _reacher_cost(d: dict) -> ReacherCostConfig:
    _check_keys("cost", d, ReacherCostConfig)
    c = ReacherCostConfig()
    out = {name: _number(f"cost.{name}", d.get(name, getattr(c, name))) for name in ("rho", "w_K", "v_K")}
    if out["rho"] <= 0:
        raise ConfigError(f"cost.rho: must be positive (Quu = 2ρI must be positive definite), got {out['rho']}")
    for name in ("w_K", "v_K"):
        if out[name] < 0:
            raise ConfigError(f"cost.{name}: must be non-negative, got {out[name]}")
    hessian = d.get("hessian", c.hessian)
    if hessian not in HESSIANS:
        raise ConfigError(f"cost.hessian: unknown value {hessian!r} (choose from {', '.join(HESSIANS)})")
    return ReacherCostConfig(hessian=hessian, **out)


HESSIANS = ("gauss-newton", "exact")
"""The Hessians a least-squares cost's expansion may use (SPEC §12)."""


def _conditions(items, nx: int, target_size: int = 0, section: str = "conditions",
                allow_empty: bool = False) -> tuple[Condition, ...]:
    if not isinstance(items, (list, tuple)) or (not items and not allow_empty):
        raise ConfigError(f"{section}: expected a non-empty array of tables [[{section}]]")
    out = []
    for i, d in enumerate(items):
        key = f"{section}[{i}]"
        _check_keys(key, d, Condition)
        if "mean" not in d:
            raise ConfigError(f"{key}.mean: missing")
        mean = _vector(f"{key}.mean", d["mean"], nx)
        cov = _matrix(f"{key}.cov", d.get("cov", [0.0] * nx), nx)
        _psd(f"{key}.cov", cov, strict=False)
        target = None
        if target_size:
            if d.get("target") is None:
                raise ConfigError(f"{key}.target: missing (this system's conditions each have a target)")
            target = _vector(f"{key}.target", d["target"], target_size)
        elif d.get("target") is not None:
            raise ConfigError(f"{key}.target: this system's conditions take no target (its cost fixes it)")
        out.append(Condition(mean=mean, cov=cov, target=target))
    return tuple(out)


def task_from_dict(data: dict) -> Task:
    """Return a validated :class:`Task` from plain data (as read from TOML)."""
    _check_keys("", data, Task)
    name = data.get("name", Task.name)
    if not isinstance(name, str):
        raise ConfigError(f"name: expected a string, got {name!r}")
    system = data.get("system", Task.system)
    if not isinstance(system, str):  # which systems exist is the task registry's (emgps_casadi.tasks.system_of)
        raise ConfigError(f"system: expected the name of a system, got {system!r}")
    horizon = data.get("horizon", Task.horizon)
    if isinstance(horizon, bool) or not isinstance(horizon, int) or horizon < 1:
        raise ConfigError(f"horizon: expected a positive integer, got {horizon!r}")
    iterations = data.get("iterations", Task.iterations)
    if isinstance(iterations, bool) or not isinstance(iterations, int) or iterations < 1:
        raise ConfigError(f"iterations: expected a positive integer, got {iterations!r}")
    schema = task_schema(system)
    sections = {}
    for key in ("physics", "cost"):
        if key in schema.sections:
            sections[key] = schema.sections[key](data.get(key, {}))
        elif data.get(key) is not None:
            raise ConfigError(f"{key}: the {system} system's task file has no [{key}] section")
        else:
            sections[key] = None
    conditions = data.get("conditions")
    if conditions is None:
        if system != Task.system:
            raise ConfigError("conditions: missing (at least one [[conditions]] table)")
        conditions = Task().conditions
    else:
        conditions = _conditions(conditions, schema.nx, schema.target_size)
    tests = _conditions(data.get("test_conditions", []), schema.nx, schema.target_size, "test_conditions",
                        allow_empty=True)
    return Task(name=name, system=system, horizon=horizon, iterations=iterations, noise=_noise(data.get("noise", {})),
                conditions=conditions, test_conditions=tests, **sections)


register_task_schema("pointmass", TaskSchema(nx=4, nu=2, sections={
    "physics": _physics, "cost": lambda d: _cost(d, 4, 2)}))
register_task_schema("reacher", TaskSchema(nx=4, nu=2, sections={"cost": _reacher_cost}, target_size=2))


def load_task(path) -> Task:
    """Return the validated :class:`Task` of a TOML task file (see ``models/pointmass.toml``)."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{path}: no such task file")
    try:
        data = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(f"{path}: not valid TOML ({err})") from None
    return task_from_dict(data)
