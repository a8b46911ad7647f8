"""The dependency direction of DESIGN.md, checked on the source.

firmware_host -> drivers, firmware_host -> control; drivers may use only
control.messages from control; control imports nothing from drivers or
firmware_host; control/messages.py imports only numpy and the standard library.
"""

from __future__ import annotations

import ast
import sys
from pathlib import Path

import pytest

from tests.conftest import REPO


def project_imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(), str(path))
    names: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module)
            names.update(f"{node.module}.{a.name}" for a in node.names)
    return names


def files(package: str) -> list[Path]:
    return sorted((REPO / package).rglob("*.py"))


@pytest.mark.parametrize("path", files("control"), ids=lambda p: str(p.relative_to(REPO)))
def test_control_is_pure(path: Path) -> None:
    bad = {n for n in project_imports(path) if n.split(".")[0] in ("drivers", "firmware_host")}
    assert not bad, f"{path.name} imports {bad}"


@pytest.mark.parametrize("path", files("drivers"), ids=lambda p: str(p.relative_to(REPO)))
def test_drivers_use_only_the_messages(path: Path) -> None:
    names = project_imports(path)
    assert not {n for n in names if n.split(".")[0] == "firmware_host"}, path.name
    control = {n for n in names if n.split(".")[0] == "control"}
    assert control <= {"control", "control.messages"} | {
        n for n in control if n.startswith("control.messages.")
    }, f"{path.name} imports {control}"


def test_messages_is_a_leaf() -> None:
    names = project_imports(REPO / "control" / "messages.py")
    top = {n.split(".")[0] for n in names}
    allowed = {"numpy", "__future__"} | set(sys.stdlib_module_names)
    assert top <= allowed, top - allowed
