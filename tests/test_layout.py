"""The layout's rules, read from the imports of every module: services never import one another
nor a tool; a tool reaches a service through its config model alone (or the bus); the common
library imports neither."""

from __future__ import annotations

import ast
from pathlib import Path

from bunny_services.registry import SERVICES

ROOT = Path(__file__).resolve().parents[1]
SERVICE_PACKAGES = {s.module.split(".")[1] for s in SERVICES}

def _imports(path: Path) -> set[str]:
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            out.add(node.module)
        elif isinstance(node, ast.Import):
            out.update(alias.name for alias in node.names)
    return out



def test_a_service_imports_no_other_service_and_no_tool() -> None:
    for package in SERVICE_PACKAGES:
        for path in (ROOT / "services" / package).rglob("*.py"):
            for name in _imports(path):
                parts = name.split(".")
                if parts[0] == "bunny_services" and len(parts) > 1:
                    assert parts[1] == package, f"{path.relative_to(ROOT)} imports {name}"


def test_a_tool_reaches_a_service_only_through_its_config_model() -> None:
    for path in (ROOT / "services" / "tools").rglob("*.py"):
        for name in _imports(path):
            parts = name.split(".")
            if parts[0] == "bunny_services" and len(parts) > 1 and parts[1] in SERVICE_PACKAGES:
                assert parts[2:] == ["config"], f"{path.relative_to(ROOT)} imports {name}"


def test_the_common_library_imports_no_service_and_no_tool() -> None:
    for path in (ROOT / "shared").rglob("*.py"):
        assert not any(n.split(".")[0] == "bunny_services" for n in _imports(path)), path.relative_to(ROOT)


def _sources() -> list[Path]:
    return [*(ROOT / "shared").rglob("*.py"), *(ROOT / "services").rglob("*.py")]


def test_the_code_checks_with_errors_not_asserts() -> None:
    """``python -O`` strips asserts: a check that matters raises (InternalError for a bug)."""
    for path in _sources():
        asserts = [n.lineno for n in ast.walk(ast.parse(path.read_text())) if isinstance(n, ast.Assert)]
        assert asserts == [], f"{path.relative_to(ROOT)}: assert on lines {asserts}"


def test_every_error_class_derives_from_bunny_error() -> None:
    """``except BunnyError`` catches every error the project raises on purpose; no two share a name."""
    bases: dict[str, set[str]] = {}
    where: dict[str, Path] = {}
    for path in _sources():
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ClassDef) and node.name.endswith("Error"):
                assert node.name not in where, f"{node.name} in {path.relative_to(ROOT)} and {where[node.name]}"
                where[node.name] = path.relative_to(ROOT)
                bases[node.name] = {b.id for b in node.bases if isinstance(b, ast.Name)}

    def rooted(name: str) -> bool:
        return name == "BunnyError" or any(rooted(b) for b in bases.get(name, ()))

    assert {"BunnyError", "InternalError", "BusError", "DecodeError"} <= set(where)
    for name, path in where.items():
        assert rooted(name), f"{path}: {name} does not derive from BunnyError"


def test_every_package_folder_is_in_the_distribution() -> None:
    """A folder of modules missing from pyproject's package list installs nowhere but an editable checkout."""
    import tomllib

    listed = set(tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"])
    found = {".".join(("bunny" if p.parts[0] == "shared" else "bunny_services", *p.parts[1:]))
             for top in ("shared", "services") for p in
             (d.relative_to(ROOT) for d in (ROOT / top, *(ROOT / top).rglob("*")) if d.is_dir() and any(d.glob("*.py")))
             if "__pycache__" not in p.parts}
    assert found == listed, f"missing: {sorted(found - listed)}; listed but absent: {sorted(listed - found)}"
