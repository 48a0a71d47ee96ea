"""The packages depend one way: clare <- service <- worker <- clare_cli (the composition root).

Read from the sources (every import statement, also those inside functions), so a forbidden import
fails here even when no test happens to run the code that holds it."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
# package -> the top-level packages of this project it may not import
FORBIDDEN = {
    "clare": {"service", "worker", "clare_cli"},
    "service": {"worker", "clare_cli"},
    "worker": {"clare_cli"},
}


def imported_packages(path: Path) -> dict[str, int]:
    """Top-level package -> the first line importing it, for every import statement in ``path``."""
    found: dict[str, int] = {}
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            names = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names = [node.module]
        else:
            continue
        for name in names:
            found.setdefault(name.split(".")[0], node.lineno)
    return found


@pytest.mark.parametrize("package", sorted(FORBIDDEN))
def test_no_package_imports_one_above_it(package: str) -> None:
    offences = [
        f"{path.relative_to(ROOT)}:{line} imports {name}"
        for path in sorted((ROOT / package).rglob("*.py"))
        for name, line in imported_packages(path).items()
        if name in FORBIDDEN[package]
    ]
    assert offences == []


def test_the_reader_sees_imports_inside_functions(tmp_path: Path) -> None:
    source = tmp_path / "module.py"
    source.write_text(
        "import os\n\n\ndef f():\n    from worker.app import app\n    import service.core, json\n"
    )
    assert imported_packages(source) == {"os": 1, "worker": 5, "service": 6, "json": 6}
