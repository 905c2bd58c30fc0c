"""Imports point down: the wire (cfot.protocol) at the bottom, the physics (cfot.plant)
and the shared optimisation code (cfot.optim) beside it, the controllers
(cfot.agents, cfot.coordinator) above, the process shells and the application on top.

Read from the source with ``ast``, so that an import inside a function counts too."""

from __future__ import annotations

import ast
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGE_DIRS = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["package-dir"]
CONTROLLERS = ("cfot.agents", "cfot.coordinator")
BOTTOM = ("cfot.plant", "cfot.optim", "cfot.protocol")


def package_of(module: str) -> str:
    """The layer a module belongs to: one of the subpackages, or "cfot" for the application."""
    for sub in ("cfot.agents", "cfot.coordinator", "cfot.plant", "cfot.protocol", "cfot.optim"):
        if module == sub or module.startswith(sub + "."):
            return sub
    return "cfot"


def modules() -> dict[str, Path]:
    """Every module of the installed namespace, by dotted name, from its folder."""
    out = {}
    for package, folder in PACKAGE_DIRS.items():
        for path in (ROOT / folder).rglob("*.py"):
            rel = path.relative_to(ROOT / folder).with_suffix("")
            parts = [p for p in rel.parts if p != "__init__"]
            name = ".".join([package, *parts])
            if package == "cfot" and parts and parts[0] in ("agents", "coordinator", "plant", "protocol"):
                continue  # not a folder of cfot/
            out[name] = path
    return out


def imports(path: Path) -> set[str]:
    found = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            found |= {alias.name for alias in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            found.add(node.module)
            found |= {f"{node.module}.{alias.name}" for alias in node.names}  # from cfot import plant
    return {name for name in found if name == "cfot" or name.startswith("cfot.")}


def importing(modules_: dict[str, Path]) -> list[tuple[str, str]]:
    return [(name, imported) for name, path in sorted(modules_.items()) for imported in sorted(imports(path))]


ALL = modules()
EDGES = importing(ALL)


def test_the_namespace_is_read_whole():
    assert {"cfot.cli", "cfot.plant.scenario", "cfot.protocol.codec", "cfot.optim.admm", "cfot.agents.process", "cfot.coordinator.process"} <= set(ALL)
    assert len(EDGES) > 50


def _real(imported: str) -> str | None:
    """The module an imported name is, or is in (``cfot.config.Config`` -> ``cfot.config``)."""
    while imported and imported not in ALL:
        imported = imported.rpartition(".")[0]
    return imported or None


@pytest.mark.parametrize("layer", BOTTOM)
def test_the_physics_the_optimisation_and_the_wire_import_no_controller_and_no_application(layer):
    climbing = []
    for name, imported in EDGES:
        target = _real(imported)
        if package_of(name) != layer or target is None or target == "cfot":
            continue
        if package_of(target) in CONTROLLERS or package_of(target) == "cfot":
            climbing.append(f"{name} imports {imported}")
    assert not climbing, "imports that climb:\n  " + "\n  ".join(climbing)


def test_the_physics_and_the_optimisation_know_nothing_of_the_wire():
    wired = [f"{n} imports {i}" for n, i in EDGES if package_of(n) in ("cfot.plant", "cfot.optim") and package_of(_real(i) or "") == "cfot.protocol"]
    assert not wired, "\n  ".join(wired)


def test_the_wire_imports_only_itself():
    others = [f"{n} imports {i}" for n, i in EDGES if package_of(n) == "cfot.protocol" and _real(i) and package_of(_real(i)) != "cfot.protocol"]
    assert not others, "\n  ".join(others)


def test_agents_and_coordinator_never_import_each_other():
    crossing = [
        f"{n} imports {i}"
        for n, i in EDGES
        if package_of(n) in CONTROLLERS and _real(i) and package_of(_real(i)) in CONTROLLERS and package_of(_real(i)) != package_of(n)
    ]
    assert not crossing, "\n  ".join(crossing)


def test_the_controllers_import_no_application_module():
    """Only their process shells may use the application's configuration and wire helpers."""
    climbing = [
        f"{n} imports {i}"
        for n, i in EDGES
        if package_of(n) in CONTROLLERS and not n.endswith(".process") and _real(i) and package_of(_real(i)) == "cfot" and _real(i) != "cfot"
    ]
    assert not climbing, "\n  ".join(climbing)


def test_the_plant_process_needs_nothing_from_the_coordinator():
    wanted = [i for n, i in EDGES if n == "cfot.plant_process" and package_of(_real(i) or "") == "cfot.coordinator"]
    assert "cfot.plant_process" in ALL and not wanted, wanted


def test_a_climbing_import_is_caught(tmp_path):
    """The reader sees an import inside a function, and from-imports of a package's module."""
    path = tmp_path / "m.py"
    path.write_text("def f():\n    from cfot.coordinator.allocation import AllocationSettings\nfrom cfot import world\n")
    assert {"cfot.coordinator.allocation", "cfot.world"} <= imports(path)
