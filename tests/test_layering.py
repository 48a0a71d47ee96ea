"""The packages depend one way: clare <- service <- worker <- clare_cli (the composition root), and
clare_client (the robot's client, a distribution of its own) <- service.

Read from the sources (every import statement, also those inside functions), so a forbidden import
fails here even when no test happens to run the code that holds it."""

from __future__ import annotations

import ast
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
# package -> the top-level packages of this project it may not import
FORBIDDEN = {
    "clare": {"service", "worker", "clare_cli", "clare_client"},
    "service": {"worker", "clare_cli"},
    "worker": {"clare_cli"},
}
SOURCES = {"clare": ROOT / "clare", "service": ROOT / "service", "worker": ROOT / "worker"}
# What a robot's computer installs, and what the HTTP edge's models are made of: no torch, SQLAlchemy,
# FastAPI or Starlette (the client does not even have pydantic), nor any of the server's packages.
ALLOWED = {
    "client/clare_client": {"clare_client", "numpy", "httpx", "msgpack", "websockets"},
    "service/schemas": {"service", "pydantic", "clare_client"},
}


def imported_modules(path: Path) -> dict[str, int]:
    """Module -> the first line importing it, for every import statement in ``path``."""
    found: dict[str, int] = {}
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            names = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names = [node.module]
        else:
            continue
        for name in names:
            found.setdefault(name, node.lineno)
    return found


def imported_packages(path: Path) -> dict[str, int]:
    """Top-level package -> the first line importing it, for every import statement in ``path``."""
    found: dict[str, int] = {}
    for name, line in imported_modules(path).items():
        found[name.split(".")[0]] = min(line, found.get(name.split(".")[0], line))
    return found


@pytest.mark.parametrize("package", sorted(FORBIDDEN))
def test_no_package_imports_one_above_it(package: str) -> None:
    offences = [
        f"{path.relative_to(ROOT)}:{line} imports {name}"
        for path in sorted(SOURCES[package].rglob("*.py"))
        for name, line in imported_packages(path).items()
        if name in FORBIDDEN[package]
    ]
    assert offences == []


@pytest.mark.parametrize("folder", sorted(ALLOWED))
def test_the_client_and_the_schemas_import_only_what_they_may(folder: str) -> None:
    """Beside the standard library, only the packages of ``ALLOWED``; in the schemas, of the service
    only the schemas themselves."""
    offences = []
    for path in sorted((ROOT / folder).rglob("*.py")):
        for name, line in imported_modules(path).items():
            top = name.split(".")[0]
            if top in sys.stdlib_module_names or top == "__future__":
                continue
            if top not in ALLOWED[folder] or (top == "service" and not name.startswith("service.schemas")):
                offences.append(f"{path.relative_to(ROOT)}:{line} imports {name}")
    assert offences == []


def test_the_reader_sees_imports_inside_functions(tmp_path: Path) -> None:
    source = tmp_path / "module.py"
    source.write_text(
        "import os\n\n\ndef f():\n    from worker.app import app\n    import service.core, json\n"
    )
    assert imported_packages(source) == {"os": 1, "worker": 5, "service": 6, "json": 6}


# Outside the registry, what would be a query of its own: SQLAlchemy's statement builders, and a
# session asked directly. Routes, the worker, the dashboard and the command call service.registry.
QUERY_BUILDERS = {"select", "update", "delete", "insert", "func", "text", "and_", "or_", "exists"}
SESSION_QUERIES = {"execute", "scalars", "scalar", "query", "get"}
QUERY_FREE = ("service", "worker", "clare_cli", "benchmarks")


def queries(path: Path) -> list[str]:
    """Where ``path`` builds a SQL statement or asks a session itself: ``select(...)`` and its kin
    (imported from sqlalchemy, or called by name), ``session.execute(...)``, ``session.get(...)``."""
    found = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.ImportFrom) and (node.module or "").split(".")[0] == "sqlalchemy":
            found += [f"{node.lineno}: imports {a.name}" for a in node.names if a.name in QUERY_BUILDERS]
        elif isinstance(node, ast.Call):
            called = node.func
            if isinstance(called, ast.Name) and called.id in QUERY_BUILDERS:
                found.append(f"{node.lineno}: {called.id}(")
            elif isinstance(called, ast.Attribute):
                owner = called.value
                name = owner.id if isinstance(owner, ast.Name) else getattr(owner, "attr", "")
                if called.attr in QUERY_BUILDERS and name == "sqlalchemy":
                    found.append(f"{node.lineno}: sqlalchemy.{called.attr}(")
                elif called.attr in SESSION_QUERIES and "session" in name.lower():
                    found.append(f"{node.lineno}: {name}.{called.attr}(")
    return found


def test_only_the_registry_queries_the_database() -> None:
    """One home per aggregate (service.registry.policies, .datasets, .stages, .modules, .jobs, ...):
    nothing outside service/registry/ writes a query of its own."""
    registry = ROOT / "service" / "registry"
    offences = [
        f"{path.relative_to(ROOT)}:{where}"
        for package in QUERY_FREE
        for path in sorted((ROOT / package).rglob("*.py"))
        if not path.is_relative_to(registry)
        for where in queries(path)
    ]
    assert offences == []


def test_the_query_reader_sees_builders_and_sessions(tmp_path: Path) -> None:
    source = tmp_path / "route.py"
    source.write_text(
        "from sqlalchemy import select\n\n\ndef f(session, sa):\n"
        "    session.scalars(select(X))\n    sa.session.get(X, 1)\n    session.add(X())\n"
    )
    assert sorted(queries(source)) == [
        "1: imports select",
        "5: select(",
        "5: session.scalars(",
        "6: session.get(",
    ]


def service_imports() -> dict[str, set[str]]:
    """Module of service/ -> the modules of service/ it imports (``from service.x import y`` names
    module ``service.x.y`` when that is a module, else ``service.x``, the package's __init__)."""
    modules = {
        ".".join(path.relative_to(ROOT).with_suffix("").parts).removesuffix(".__init__"): path
        for path in (ROOT / "service").rglob("*.py")
    }
    graph: dict[str, set[str]] = {}
    for name, path in modules.items():
        targets: set[str] = set()
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                wanted = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                wanted = [
                    f"{node.module}.{a.name}" if f"{node.module}.{a.name}" in modules else node.module
                    for a in node.names
                ]
            else:
                continue
            targets |= {w for w in wanted if w in modules and w != name}
        graph[name] = targets
    return graph


def longest_chain(graph: dict[str, set[str]]) -> list[str]:
    """The longest path of imports; AssertionError naming the loop when there is one."""
    longest: dict[str, list[str]] = {}

    def walk(module: str, path: tuple[str, ...]) -> list[str]:
        assert module not in path, "import cycle: " + " -> ".join((*path, module))
        if module not in longest:
            below = [walk(target, (*path, module)) for target in sorted(graph[module])]
            longest[module] = [module, *max(below, key=len, default=[])]
        return longest[module]

    return max((walk(module, ()) for module in sorted(graph)), key=len)


def test_import_chains_inside_the_service_are_short_and_never_loop() -> None:
    """At most 8 modules from the app factory down to the registry's tables (it was 12)."""
    chain = longest_chain(service_imports())
    assert len(chain) <= 8, " -> ".join(chain)


def test_the_chain_reader_finds_loops_and_the_longest_path() -> None:
    assert longest_chain({"a": {"b"}, "b": {"c"}, "c": set(), "d": {"c"}}) == ["a", "b", "c"]
    with pytest.raises(AssertionError, match="a -> b -> a"):
        longest_chain({"a": {"b"}, "b": {"a"}})


@pytest.mark.parametrize("package", [*sorted(SOURCES), "clare_cli", "client/clare_client"])
def test_every_source_folder_is_a_package(package: str) -> None:
    """setuptools' find_packages (and so a wheel of the project) only takes folders with __init__.py."""
    folders = {path.parent for path in (ROOT / package).rglob("*.py")}
    assert sorted(str(f.relative_to(ROOT)) for f in folders if not (f / "__init__.py").is_file()) == []
