"""The dependency rules of docs/architecture.md, enforced by reading every import.

Imports under ``if TYPE_CHECKING:`` are not counted: they never run.
"""

from __future__ import annotations

import ast
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("drivers", "identification", "tuner")

# Which of our own modules each room may import, by dotted prefix (most specific room
# wins). A module may always import its own room.
RULES: dict[str, set[str]] = {
    "identification": set(),
    "drivers": {"drivers"},
    # The virtual drive is the "hardware": it shares the standard's vocabulary and the
    # error tree with the host side, nothing of the host's drive link or profiles; and
    # the biquad formulas (drivers.filters, pure maths) its emulated Ingenia firmware runs.
    "drivers.virtual": {"drivers.errors", "drivers.cia402.states", "drivers.filters"},
    # The buses servotune opens itself are python-can's, changed: nothing of the drive link.
    "drivers.interfaces": set(),
    "tuner": {"tuner", "drivers", "identification"},
    # Pure control maths: no bus, no archive, no command line.
    "tuner.design": {"identification", "tuner.errors", "drivers.filters"},
    "tuner.archive": {"tuner.errors", "tuner"},
    "tuner.commissioning": {
        "drivers",
        "identification",
        "tuner.errors",
        "tuner.design",
        "tuner.archive",
        "tuner",
    },
}
# Never imported from these rooms, whatever the rule above allows.
FORBIDDEN: dict[str, set[str]] = {
    "tuner.archive": {"tuner.cli", "tuner.commissioning", "tuner.design", "tuner.report"},
    "tuner.commissioning": {"tuner.cli", "tuner.report"},
    # The host learns the axis over the bus: only the sim command and --sim's
    # in-process start import the virtual drive.
    "tuner": {"drivers.virtual"},
    "drivers": {"drivers.virtual"},
}
# Modules allowed to import the virtual drive (to run it, never to read its plant).
RUNS_THE_VIRTUAL_DRIVE = {"tuner.cli.sim", "drivers.cia402.connect"}
# click is the command line's: no other room imports it.
CLICK_ROOMS = ("tuner.cli",)
# The drive link's modules in the order they may depend on each other (one way).
CIA402_ORDER = ("states", "dictionary", "experiment", "drive", "connect")
# identification is numbers in, model out: numpy/scipy and the standard library only.
IDENTIFICATION_THIRD_PARTY = {"numpy", "scipy"}


def _type_checking_block(node: ast.AST) -> bool:
    return (
        isinstance(node, ast.If)
        and isinstance(node.test, ast.Name)
        and node.test.id == "TYPE_CHECKING"
    )


def imported_modules(path: Path) -> set[str]:
    """Dotted names of every module a source file imports at run time (absolute imports)."""
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    names: set[str] = set()

    def visit(node: ast.AST) -> None:
        if _type_checking_block(node):
            return
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names.add(node.module)
            # ``from tuner.commissioning import apply`` imports tuner.commissioning.apply
            names.update(f"{node.module}.{alias.name}" for alias in node.names)
        for child in ast.iter_child_nodes(node):
            visit(child)

    visit(tree)
    return names


def imported_top_levels(path: Path) -> set[str]:
    return {name.split(".")[0] for name in imported_modules(path)}


def module_name(path: Path, root: Path) -> str:
    parts = list(path.relative_to(root).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _within(name: str, prefix: str) -> bool:
    return name == prefix or name.startswith(prefix + ".")


def _room(module: str, rooms: dict[str, set[str]]) -> str | None:
    matches = [r for r in rooms if _within(module, r)]
    return max(matches, key=len) if matches else None


def _own(name: str) -> bool:
    return name.split(".")[0] in PACKAGES


def violations(package: str, root: Path = ROOT) -> list[str]:
    found = []
    for path in sorted((root / package).rglob("*.py")):
        module = module_name(path, root)
        room = _room(module, RULES)
        assert room is not None
        allowed = RULES[room] | {room}
        imported = {name for name in imported_modules(path) if _own(name)}
        for name in sorted(imported):
            where = f"{path.relative_to(root).as_posix()} imports {name}"
            if not any(_within(name, ok) for ok in allowed):
                found.append(where)
                continue
            forbidden = set().union(*(v for r, v in FORBIDDEN.items() if _within(module, r)))
            runs_it = _within(name, "drivers.virtual") and (
                module in RUNS_THE_VIRTUAL_DRIVE or _within(module, "drivers.virtual")
            )
            if any(_within(name, bad) for bad in forbidden) and not runs_it:
                found.append(where)
    return found


@pytest.mark.parametrize("package", PACKAGES)
def test_package_imports_follow_the_dependency_rule(package: str) -> None:
    assert violations(package) == []


def test_identification_uses_only_numpy_scipy_and_stdlib() -> None:
    stdlib = set(sys.stdlib_module_names)
    bad = []
    for path in sorted((ROOT / "identification").rglob("*.py")):
        for name in imported_top_levels(path):
            if name not in stdlib | IDENTIFICATION_THIRD_PARTY | {"identification", "__future__"}:
                bad.append(f"{path.relative_to(ROOT)} imports {name}")
    assert bad == []


def test_only_the_command_line_imports_click() -> None:
    bad = []
    for package in PACKAGES:
        for path in sorted((ROOT / package).rglob("*.py")):
            module = module_name(path, ROOT)
            if any(_within(module, room) for room in CLICK_ROOMS):
                continue
            if "click" in imported_top_levels(path):
                bad.append(module)
    assert bad == []


def test_the_drive_link_depends_one_way() -> None:
    bad = []
    for i, name in enumerate(CIA402_ORDER):
        later = {f"drivers.cia402.{m}" for m in CIA402_ORDER[i + 1 :]}
        for imported in imported_modules(ROOT / "drivers" / "cia402" / f"{name}.py"):
            if imported in later:
                bad.append(f"drivers.cia402.{name} imports {imported}")
    assert bad == []


def test_the_rule_catches_a_drivers_module_importing_tuner(tmp_path: Path) -> None:
    (tmp_path / "drivers").mkdir()
    (tmp_path / "drivers" / "bad.py").write_text("import tuner.cli\nfrom tuner import x\n")
    assert violations("drivers", tmp_path) == [
        "drivers/bad.py imports tuner",
        "drivers/bad.py imports tuner.cli",
        "drivers/bad.py imports tuner.x",
    ]


def test_the_rule_catches_design_importing_the_drive_link(tmp_path: Path) -> None:
    (tmp_path / "tuner" / "design").mkdir(parents=True)
    (tmp_path / "tuner" / "design" / "bad.py").write_text(
        "from typing import TYPE_CHECKING\n"
        "from drivers.cia402 import Drive\n"
        "if TYPE_CHECKING:\n    from tuner.archive import RunWriter\n"
    )
    assert violations("tuner", tmp_path) == [
        "tuner/design/bad.py imports drivers.cia402",
        "tuner/design/bad.py imports drivers.cia402.Drive",
    ]


def test_the_rule_catches_host_code_reading_the_virtual_plant(tmp_path: Path) -> None:
    (tmp_path / "tuner" / "commissioning").mkdir(parents=True)
    (tmp_path / "tuner" / "commissioning" / "bad.py").write_text(
        "from drivers.virtual.plant import load_plant\n"
    )
    assert violations("tuner", tmp_path) == [
        "tuner/commissioning/bad.py imports drivers.virtual.plant",
        "tuner/commissioning/bad.py imports drivers.virtual.plant.load_plant",
    ]
