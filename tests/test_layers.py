"""The layers contract: what may import what, and no import cycles (run by ``make test``).

Every import counts, at module level or inside a function, because a function-level import is still a
dependency (it only hides a cycle). The layers, lowest first::

    simulator  <  library_store (and migrations)  <  service

Inside ``service``: ``settings``, ``metrics``, ``vocabulary`` and ``logs`` are leaves, then
``rl < reuse < control < experiments``, and the API and the commands on top. Nothing imports upward, and the
simulator (the plant, its environments and the simulator process) never imports torch or
Stable-Baselines3.
"""

from __future__ import annotations

import ast
from collections.abc import Iterator
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("simulator", "library_store", "migrations", "service")

_LEAVES = ("service.settings", "service.metrics", "service.vocabulary", "service.logs")
_TOP = ("service.api", "service.commands", "service.cli")
_ABOVE_CONTROL = ("service.experiments", *_TOP)
_ABOVE_REUSE = ("service.control", *_ABOVE_CONTROL)
_ABOVE_LEAVES = ("service.rl", "service.reuse", *_ABOVE_REUSE)

#: (importer prefix, forbidden prefixes): a module under the importer may import none of these.
FORBIDDEN: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("simulator", ("library_store", "migrations", "service", "torch", "stable_baselines3")),
    ("library_store", ("service",)),
    ("migrations", ("service",)),
    *((leaf, _ABOVE_LEAVES) for leaf in _LEAVES),
    ("service.rl", ("service.reuse", *_ABOVE_REUSE)),
    ("service.reuse", _ABOVE_REUSE),
    ("service.control", _ABOVE_CONTROL),
    ("service.experiments", _TOP),
    ("service.api", ("service.commands", "service.cli")),
)

#: (module, forbidden prefix) pairs allowed anyway, each with its reason; none today.
ALLOWED: frozenset[tuple[str, str]] = frozenset()


def _modules() -> dict[str, Path]:
    modules: dict[str, Path] = {}
    for package in PACKAGES:
        for path in (ROOT / package).rglob("*.py"):
            parts = path.relative_to(ROOT).with_suffix("").parts
            if parts[-1] == "__init__":
                parts = parts[:-1]
            modules[".".join(parts)] = path
    return modules


MODULES = _modules()


def _type_only(tree: ast.Module) -> set[int]:
    """Ids of the import nodes under ``if TYPE_CHECKING:`` (annotations only, never executed)."""
    hidden: set[int] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.If) and isinstance(node.test, ast.Name) and node.test.id == "TYPE_CHECKING":
            hidden.update(id(inner) for stmt in node.body for inner in ast.walk(stmt))
    return hidden


def _imports(module: str, path: Path, runtime: bool = False) -> Iterator[str]:
    """Every name ``module`` imports (absolute), at any depth of its code; ``runtime`` leaves out the
    imports made for type annotations only (``if TYPE_CHECKING:``), which cannot form a cycle."""
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    tree = ast.parse(path.read_text(), str(path))
    skipped = _type_only(tree) if runtime else set()
    for node in ast.walk(tree):
        if id(node) in skipped:
            continue
        if isinstance(node, ast.Import):
            yield from (alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package
                for _ in range(node.level - 1):
                    anchor = anchor.rpartition(".")[0]
                base = f"{anchor}.{base}" if base else anchor
            yield base
            yield from (f"{base}.{alias.name}" for alias in node.names)


def _resolve(name: str) -> str | None:
    """The project module ``name`` refers to (a module, or the module holding an imported object)."""
    while name and name not in MODULES:
        name = name.rpartition(".")[0]
    return name or None


def _under(name: str, prefix: str) -> bool:
    return name == prefix or name.startswith(prefix + ".")


def test_the_modules_are_found() -> None:
    expected = {"simulator.plant", "library_store.store", "service.control.plant", "service.rl.ppo"}
    assert expected <= set(MODULES)


@pytest.mark.parametrize("module", sorted(MODULES))
def test_nothing_imports_upward(module: str) -> None:
    rules = [forbidden for importer, forbidden in FORBIDDEN if _under(module, importer)]
    bad = sorted(
        {
            name
            for name in _imports(module, MODULES[module])
            for forbidden in rules
            for prefix in forbidden
            if _under(name, prefix) and (module, prefix) not in ALLOWED
        }
    )
    assert not bad, f"{module} imports {bad}, which its layer may not depend on"


def _strongly_connected(graph: dict[str, set[str]]) -> list[list[str]]:
    """Tarjan's components with more than one module (each one is an import cycle)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []

    def visit(node: str) -> None:
        index[node] = low[node] = len(index)
        stack.append(node)
        on_stack.add(node)
        for target in graph[node]:
            if target not in index:
                visit(target)
                low[node] = min(low[node], low[target])
            elif target in on_stack:
                low[node] = min(low[node], index[target])
        if low[node] == index[node]:
            component = []
            while True:
                member = stack.pop()
                on_stack.discard(member)
                component.append(member)
                if member == node:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    for node in sorted(graph):
        if node not in index:
            visit(node)
    return found


def test_no_import_cycles() -> None:
    graph: dict[str, set[str]] = {module: set() for module in MODULES}
    for module, path in MODULES.items():
        for name in _imports(module, path, runtime=True):
            target = _resolve(name)
            if target is not None and target != module:
                graph[module].add(target)
    assert _strongly_connected(graph) == []


def test_the_cycle_finder_finds_a_cycle() -> None:
    assert _strongly_connected({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]


def test_the_plant_environment_loads_no_torch() -> None:
    """``gymnasium.make("FuelTanks-v0")`` and the simulator process's modules run without torch or SB3."""
    import subprocess
    import sys

    code = (
        "import sys, gymnasium, simulator, simulator.runner, simulator.vector\n"
        "gymnasium.make('FuelTanks-v0').reset(seed=0)\n"
        "print(sorted(m for m in ('torch', 'stable_baselines3') if m in sys.modules))\n"
    )
    done = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=False
    )
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "[]"
