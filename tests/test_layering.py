"""The dependency rule of architecture.md, enforced by reading every import."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("drivers", "identification", "tuner")
# Which of our own packages each package may import.
ALLOWED = {
    "identification": {"identification"},
    "drivers": {"drivers"},
    "tuner": {"tuner", "drivers", "identification"},
}
# identification is numbers in, model out: numpy/scipy and the standard library only.
IDENTIFICATION_THIRD_PARTY = {"numpy", "scipy"}


def imported_top_levels(path: Path) -> set[str]:
    """Top-level names of every module a source file imports (absolute imports)."""
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    names: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(alias.name.split(".")[0] for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names.add(node.module.split(".")[0])
    return names


def violations(package: str, root: Path = ROOT) -> list[str]:
    found = []
    for path in sorted((root / package).rglob("*.py")):
        for name in imported_top_levels(path):
            if name in PACKAGES and name not in ALLOWED[package]:
                found.append(f"{path.relative_to(root)} imports {name}")
    return found


@pytest.mark.parametrize("package", PACKAGES)
def test_package_imports_follow_the_dependency_rule(package: str) -> None:
    assert violations(package) == []


def test_identification_uses_only_numpy_scipy_and_stdlib() -> None:
    import sys

    stdlib = set(sys.stdlib_module_names)
    bad = []
    for path in sorted((ROOT / "identification").rglob("*.py")):
        for name in imported_top_levels(path):
            if name not in stdlib | IDENTIFICATION_THIRD_PARTY | {"identification", "__future__"}:
                bad.append(f"{path.relative_to(ROOT)} imports {name}")
    assert bad == []


def test_the_rule_catches_a_drivers_module_importing_tuner(tmp_path: Path) -> None:
    (tmp_path / "drivers").mkdir()
    (tmp_path / "drivers" / "bad.py").write_text("import tuner.cli\nfrom tuner import x\n")
    assert violations("drivers", tmp_path) == [
        "drivers/bad.py imports tuner",
    ]
