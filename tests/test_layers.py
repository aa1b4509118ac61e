"""Every import points down: control_core <- devices <- server <- web <- fes_station.

The imports are read from the source (ast), so a lazy import inside a function and one under
``TYPE_CHECKING`` count like any other: each is a dependency of the module that has it.
"""

from __future__ import annotations

import ast
from collections.abc import Iterator
from functools import cache
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

LAYERS = ("control_core", "devices", "server", "web", "fes_station")
"""The project's packages, lowest first: a package may import only those before it."""

PRODUCTION_ROOT = "fes_station.serve"
"""What builds and runs the station with a person (the ``serve`` command)."""


def _module_name(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _imported(tree: ast.AST) -> Iterator[str]:
    """Every absolute module name ``tree`` imports (``from a.b import c`` also yields ``a.b.c``:
    ``c`` may be a module)."""
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            yield from (alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module is not None:
            assert node.level == 0, "the project uses absolute imports only"
            yield node.module
            yield from (f"{node.module}.{alias.name}" for alias in node.names)


@cache
def import_graph() -> dict[str, frozenset[str]]:
    """Each module of the project's packages and the project modules it imports."""
    sources = {
        _module_name(path): path for layer in LAYERS for path in (ROOT / layer).rglob("*.py")
    }
    return {
        module: frozenset(
            name for name in _imported(ast.parse(path.read_text(), str(path))) if name in sources
        )
        for module, path in sources.items()
    }


def _package(module: str) -> str:
    return module.split(".", maxsplit=1)[0]


def _reachable(start: str) -> set[str]:
    graph = import_graph()
    seen = {start}
    stack = [start]
    while stack:
        for name in graph[stack.pop()]:
            if name not in seen:
                seen.add(name)
                stack.append(name)
    return seen


def test_the_graph_sees_the_imports_it_judges() -> None:
    graph = import_graph()
    assert "web.clinician_ui" in graph["fes_station.serve"]  # lazy, inside a method
    assert "server.services.login" in graph["web.ui_tab"]
    assert "control_core.pipeline" in graph["server.runtime.tick"]
    assert {_package(module) for module in graph} == set(LAYERS)


@pytest.mark.parametrize("layer", LAYERS)
def test_a_layer_imports_only_the_layers_below_it(layer: str) -> None:
    higher = set(LAYERS[LAYERS.index(layer) + 1 :])
    upward = sorted(
        f"{module} imports {name}"
        for module, names in import_graph().items()
        if _package(module) == layer
        for name in names
        if _package(name) in higher
    )
    assert upward == []


def _imports_of(prefix: str, imported: str) -> list[str]:
    """The imports of ``imported`` or its submodules by the modules under ``prefix``."""
    return sorted(
        f"{module} imports {name}"
        for module, names in import_graph().items()
        if module == prefix or module.startswith(f"{prefix}.")
        for name in names
        if name == imported or name.startswith(f"{imported}.")
    )


def test_the_database_layer_imports_no_security_code() -> None:
    assert _imports_of("server.db", "server.security") == []


def test_services_use_the_recording_package_api_only() -> None:
    found = _imports_of("server.services", "server.recording")
    assert found
    assert [line for line in found if not line.endswith(" imports server.recording")] == []


def test_the_production_station_takes_nothing_from_the_simulation_tools() -> None:
    reachable = _reachable(PRODUCTION_ROOT)
    assert "server.station_service" in reachable
    assert "server.simulation" not in reachable
