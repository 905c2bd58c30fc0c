"""cfot installs as one import namespace: a wheel holds cfot/ and its metadata only, so
it installs beside distributions named agents, plant, protocol or coordinator."""

from __future__ import annotations

import shutil
import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SUBPACKAGES = ("agents", "coordinator", "plant", "protocol", "optim")


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    """The wheel pip builds of a copy of the sources (setuptools would leave build/ in the tree)."""
    source, out = tmp_path_factory.mktemp("source"), tmp_path_factory.mktemp("wheel")
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())
    for name in ("pyproject.toml", project["project"]["readme"]):
        shutil.copy(ROOT / name, source / name)
    for folder in project["tool"]["setuptools"]["package-dir"].values():
        shutil.copytree(ROOT / folder, source / folder, ignore=shutil.ignore_patterns("__pycache__"))
    build = subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", str(out), str(source)],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert build.returncode == 0, build.stderr[-2000:]
    (path,) = out.glob("cfot-*.whl")
    return path


def test_the_wheel_holds_only_cfot_and_its_metadata(wheel):
    names = zipfile.ZipFile(wheel).namelist()
    top = {name.split("/")[0] for name in names}
    (dist_info,) = [t for t in top if t.endswith(".dist-info")]
    assert top == {"cfot", dist_info}, f"top-level entries beside cfot: {sorted(top - {'cfot', dist_info})}"
    for sub in SUBPACKAGES:
        assert f"cfot/{sub}/__init__.py" in names, f"cfot.{sub} is not in the wheel"
    assert "cfot/plant/scenarios/rotterdam.toml" in names, "the builtin scenarios do not travel with the package"


def test_installed_from_the_wheel_cfot_imports_and_the_folders_names_do_not(wheel, tmp_path):
    target = tmp_path / "site"
    install = subprocess.run(
        [sys.executable, "-m", "pip", "install", "--no-deps", "-q", "--target", str(target), str(wheel)],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert install.returncode == 0, install.stderr[-2000:]
    probe = f"""
import importlib, sys
sys.path.insert(0, {str(target)!r})
import cfot.plant.scenario, cfot.protocol, cfot.agents.controller, cfot.coordinator.negotiation, cfot.cli
assert cfot.plant.scenario.__file__.startswith({str(target)!r}), cfot.plant.scenario.__file__
assert "rotterdam" in cfot.plant.scenario.builtin_scenarios()
cfot.plant.scenario.load_scenario("rotterdam")
for name in ("agents", "plant", "protocol", "coordinator"):
    try:
        importlib.import_module(name)
    except ImportError:
        continue
    raise SystemExit(f"import {{name}} works: {{sys.modules[name].__file__}}")
"""
    # From a directory outside the repository, so that its folders are not on the path.
    result = subprocess.run([sys.executable, "-c", probe], cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stdout + result.stderr[-2000:]
