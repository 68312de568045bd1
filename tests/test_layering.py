"""The architecture as a checked claim: the loop imports nothing protocol-specific, and package
dependencies point one way (controller <- drivers <- runtime <- virtual_rig <- hil)."""
import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PROTOCOL_SPECIFIC = ("drivers.protocol_v1", "drivers.cia402", "drivers.dbc_sensor", "canopen", "cantools")


def imports(path: Path) -> set[str]:
    """Every module a file imports, at any depth (function-level imports included)."""
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            out.add(node.module)
    return out


@pytest.mark.parametrize("module", ["hil/process/control.py", "hil/process/supervisor.py"])
def test_the_loop_and_the_supervisor_import_nothing_protocol_specific(module):
    bad = {m for m in imports(ROOT / module) if m.startswith(PROTOCOL_SPECIFIC)}
    assert not bad, f"{module} imports {bad}"


ALLOWED = {   # package -> the project packages it may import
    "controller": set(),
    "drivers": {"controller"},
    "runtime": {"controller", "drivers"},
    "virtual_rig": {"controller", "drivers", "runtime"},
    "hil": {"controller", "drivers", "runtime", "virtual_rig"},
}


@pytest.mark.parametrize("package", sorted(ALLOWED))
def test_dependencies_point_one_way(package):
    found = {}
    for f in (ROOT / package).rglob("*.py"):
        for m in imports(f):
            top = m.split(".")[0]
            if top in ALLOWED and top != package and top not in ALLOWED[package]:
                found.setdefault(top, []).append(str(f.relative_to(ROOT)))
    assert not found, f"{package} imports {found}"
