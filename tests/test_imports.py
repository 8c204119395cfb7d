"""Layout checks: imports inside a subpackage run one way, and ``__all__`` lists public names only.

The import graph is read from the source (every ``import`` statement, including those inside
functions), so a cycle hidden behind a lazy import is found too.
"""

from __future__ import annotations

import ast
import importlib
import inspect
from pathlib import Path

import pytest

import emgps_casadi

PACKAGE_ROOT = Path(emgps_casadi.__file__).parent


def module_imports(subpackage: str) -> dict[str, set[str]]:
    """Return, for each module of ``emgps_casadi.<subpackage>``, the sibling modules it imports."""
    folder = PACKAGE_ROOT / subpackage
    names = {p.stem for p in folder.glob("*.py") if p.stem != "__init__"}
    graph = {}
    for name in names:
        deps = set()
        for node in ast.walk(ast.parse((folder / f"{name}.py").read_text())):
            if isinstance(node, ast.ImportFrom) and node.level == 1:
                # "from .x import y" names module x; "from . import x, y" names x and y.
                targets = [node.module.split(".")[0]] if node.module else [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                prefix = f"emgps_casadi.{subpackage}."
                targets = [node.module[len(prefix):].split(".")[0]] if node.module.startswith(prefix) else []
            else:
                continue
            deps.update(t for t in targets if t in names and t != name)
        graph[name] = deps
    return graph


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """Return one import cycle of ``graph`` as a list of modules, or ``None``."""
    state: dict[str, int] = {}
    path: list[str] = []

    def visit(u):
        state[u] = 1
        path.append(u)
        for v in sorted(graph[u]):
            if state.get(v) == 1:
                return path[path.index(v):] + [v]
            if v not in state and (cycle := visit(v)):
                return cycle
        path.pop()
        state[u] = 2
        return None

    for u in sorted(graph):
        if u not in state and (cycle := visit(u)):
            return cycle
    return None


def test_cycle_finder_finds_a_cycle():
    # Negative control: the checker is able to fail.
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b"}, "b": set()}) is None


@pytest.mark.parametrize("subpackage", ["dynamics", "policy"])
def test_subpackage_imports_run_one_way(subpackage):
    graph = module_imports(subpackage)
    assert graph, subpackage
    assert find_cycle(graph) is None, find_cycle(graph)


def test_dynamics_identification_modules_in_their_order():
    graph = module_imports("dynamics")
    # latent ← likelihood ← identification ← fit (the containers sit below the graph and the fits).
    assert graph["likelihood"].isdisjoint({"identification", "fit"}) and "fit" not in graph["identification"]
    assert graph["latent"].isdisjoint({"likelihood", "identification", "fit"})


@pytest.mark.parametrize("subpackage", ["dynamics", "policy"])
def test_all_lists_public_documented_names(subpackage):
    module = importlib.import_module(f"emgps_casadi.{subpackage}")
    exported = set(module.__all__)
    assert len(exported) == len(module.__all__), "duplicates in __all__"
    submodules = {p.stem for p in (PACKAGE_ROOT / subpackage).glob("*.py")}
    public = {n for n, v in vars(module).items() if not n.startswith("_") and not inspect.ismodule(v)}
    public -= {"annotations"}
    assert public == exported, (sorted(public - exported), sorted(exported - public))
    for name in exported:
        obj = getattr(module, name)
        # A function named like its module would hide the module (``package.name`` is the function).
        assert not name.startswith("_") and name not in submodules, name
        if callable(obj):
            assert inspect.getdoc(obj), f"{subpackage}.{name} has no docstring"


STAGES = {
    # the shared vocabulary at the bottom, then the pipeline in its order (README "Layout")
    "numerics": 0, "files": 0, "errors": 0, "settings": 0, "casadi_buffers": 0, "compiled_kernels": 0, "config": 1, "costs": 1, "casadi_cost": 1, "controllers": 2,
    "envs": 3, "rollouts": 3, "trajopt": 4, "tasks": 4, "evaluation": 4, "learning_loop": 4, "inference": 5, "dynamics": 6,
    "em": 7, "policy": 8, "gps": 9, "study": 11, "bench": 12, "cli": 13,
}


def stage_imports() -> list[tuple[str, str, str]]:
    """Return ``(file, its stage, imported stage)`` for every import of one package module by another."""
    out = []
    for path in PACKAGE_ROOT.rglob("*.py"):
        rel = path.relative_to(PACKAGE_ROOT)
        if rel.parts == ("__init__.py",):
            continue  # the package's front door re-exports from every stage
        stage = rel.parts[0].removesuffix(".py")
        package = ["emgps_casadi", *rel.parts[:-1]]
        for node in ast.walk(ast.parse(path.read_text())):
            if not isinstance(node, ast.ImportFrom):
                continue
            if node.level:
                base = package[: len(package) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
                names = [target + "." + a.name for a in node.names] if not node.module else [target]
            else:
                names = [node.module or ""]
            for name in names:
                parts = name.split(".")
                if parts[0] == "emgps_casadi" and len(parts) > 1 and parts[1] in STAGES:
                    out.append((str(rel), stage, parts[1]))
    return out


def test_stages_import_downwards_only():
    imports = stage_imports()
    assert len(imports) > 50
    assert {s for _, s, _ in imports} <= set(STAGES), "a module outside the known stages"
    upward = [(f, s, t) for f, s, t in imports if STAGES[t] > STAGES[s]]
    assert upward == [], upward
