"""core and perception never import pybullet (statically or at import time)."""

import ast
import subprocess
import sys
from pathlib import Path

import unveiler

PACKAGE = Path(unveiler.__file__).parent
SIMULATOR_FREE = ("core", "perception", "selectors", "executors")


def imported_modules(path: Path) -> set[str]:
    names = set()
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            names.update(alias.name.split(".")[0] for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module:
            names.add(node.module.split(".")[0])
    return names


def test_no_source_file_outside_sim_imports_pybullet():
    offenders = [
        str(path.relative_to(PACKAGE))
        for package in SIMULATOR_FREE
        for path in (PACKAGE / package).rglob("*.py")
        if "pybullet" in imported_modules(path) or "pybullet_data" in imported_modules(path)
    ]
    assert offenders == []


def test_importing_the_library_loads_no_simulator():
    code = (
        "import sys, unveiler, unveiler.core, unveiler.perception, unveiler.selectors, unveiler.executors;"
        "unveiler.available_selectors();"
        "print(sorted(m for m in sys.modules if m.split('.')[0] in ('pybullet', 'pybullet_data', 'torch')))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip()
    assert out == "[]"  # neither the simulator nor torch is pulled in by the foundation


def test_the_rgbd_planner_and_scene_loading_load_no_simulator():
    assert "pybullet" not in imported_modules(PACKAGE / "planner.py")
    code = (
        "import sys, unveiler.planner, unveiler.perception.scenes, unveiler.eval.scene_selection;"
        "print(sorted(m for m in sys.modules if m.split('.')[0] in ('pybullet', 'pybullet_data')))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip()
    assert out == "[]"
