"""The layers hold: common/ imports no service and no tool; a service imports only common/ and
itself (services meet on the wire); nothing shipped to a Pi imports lab/ or deploy/."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


def imported_modules(path: Path) -> set[str]:
    """Every module a file imports, anywhere in it (function-level imports included)."""
    names: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module)
    return names


def package_files(folder: str) -> list[Path]:
    return sorted((ROOT / folder).rglob("*.py"))


@pytest.mark.parametrize("path", package_files("common"), ids=lambda p: str(p.relative_to(ROOT)))
def test_common_imports_no_service_and_no_tool(path):
    bad = {m for m in imported_modules(path) if m.split(".")[0] in ("services", "lab", "deploy", "plcsafe")}
    assert not bad, f"{path.relative_to(ROOT)} imports {sorted(bad)}"


@pytest.mark.parametrize("path", package_files("services"), ids=lambda p: str(p.relative_to(ROOT)))
def test_a_service_imports_only_common_and_itself(path):
    rel = path.relative_to(ROOT / "services")
    own = f"services.{rel.parts[0]}" if len(rel.parts) > 1 else "services"
    bad = set()
    for m in imported_modules(path):
        top = m.split(".")[0]
        if top in ("lab", "deploy", "plcsafe", "tests", "reference"):
            bad.add(m)
        elif top == "services" and m != "services" and not (m == own or m.startswith(own + ".")):
            bad.add(m)
    assert not bad, f"{path.relative_to(ROOT)} imports {sorted(bad)}"


def test_no_benchmark_or_reference_is_left_inside_a_service():
    left = [p.relative_to(ROOT) for p in package_files("services") if p.name in ("bench.py", "naive.py", "stallprobe.py")]
    assert not left, left
