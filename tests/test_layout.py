"""The layout is the architecture: each service folder depends on ``services.core`` (and the twin,
``sim``, for its twin backends and measurements), never on a sibling service's modules."""
from __future__ import annotations

import ast

from tests.conftest import ROOT

SERVICES = sorted(p.name for p in (ROOT / "services").iterdir() if (p / "__init__.py").exists() and p.name != "core")
# the one place that assembles a whole cell in one process (``poker-robot``) imports every service
COMPOSITION_ROOT = ROOT / "services" / "conductor" / "robot.py"


def imported_modules(path) -> set[str]:
    tree = ast.parse(path.read_text(), str(path))
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names.add(node.module)
    return names


def test_no_service_imports_a_sibling_service():
    crossings = []
    for service in SERVICES:
        for path in sorted((ROOT / "services" / service).rglob("*.py")):
            if path == COMPOSITION_ROOT:
                continue
            for module in imported_modules(path):
                parts = module.split(".")
                if parts[0] == "services" and len(parts) > 1 and parts[1] not in ("core", service):
                    crossings.append(f"{path.relative_to(ROOT)} imports {module}")
    assert not crossings, "\n".join(crossings)


def test_core_and_the_twin_import_no_service():
    crossings = []
    for folder in (ROOT / "services" / "core", ROOT / "sim"):
        for path in sorted(folder.rglob("*.py")):
            for module in imported_modules(path):
                parts = module.split(".")
                allowed = ("core",) if folder.name == "core" else ("core", "arm")  # the twin moves the arm's kinematics
                if parts[0] == "services" and len(parts) > 1 and parts[1] not in allowed:
                    crossings.append(f"{path.relative_to(ROOT)} imports {module}")
    assert not crossings, "\n".join(crossings)
