"""core and perception never import pybullet (statically or at import time); the import graph
goes one way down to core, without cycles."""

import ast
import re
import subprocess
import sys
from pathlib import Path

import unveiler

PACKAGE = Path(unveiler.__file__).parent
SIMULATOR_FREE = ("core", "perception", "selectors", "executors")
# nn (network building blocks and checkpoints) imports only core; the learned segmenter in
# perception builds on it, as the learned selectors and executors do.
FOUNDATION = {"core": ("core",), "nn": ("core", "nn"), "perception": ("core", "nn", "perception")}
"""Layer -> the packages of unveiler its modules may import."""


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


def test_the_report_modules_load_neither_torch_nor_the_simulator():
    # Reports format what they are handed: writing one needs no model and no simulator, and the
    # held-out selection report reads demonstrations through the torch-free training.data.
    code = (
        "import sys, unveiler.eval.selection, unveiler.eval.report, unveiler.eval.tables, unveiler.eval.figures, unveiler.eval.efficiency;"
        "print(sorted(m for m in sys.modules if m.split('.')[0] in ('pybullet', 'pybullet_data', 'torch')))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip()
    assert out == "[]"


def module_names() -> dict[str, Path]:
    """Dotted module name -> source file, for every module of the package."""
    names = {}
    for path in PACKAGE.rglob("*.py"):
        parts = ("unveiler", *path.relative_to(PACKAGE).with_suffix("").parts)
        names[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return names


def unveiler_imports(path: Path, modules: dict[str, Path]) -> set[str]:
    """The package's modules ``path`` imports anywhere in it (function-level imports too)."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            found.add(node.module)
            found.update(f"{node.module}.{alias.name}" for alias in node.names)
    return {name for name in found if name in modules}


def test_core_and_perception_import_nothing_above_them():
    modules = module_names()
    offenders = []
    for layer, allowed in FOUNDATION.items():
        for path in (PACKAGE / layer).rglob("*.py"):
            for name in unveiler_imports(path, modules):
                if name.split(".")[1] not in allowed:
                    offenders.append(f"{path.relative_to(PACKAGE)} imports {name}")
    assert offenders == []


def test_core_names_no_module_of_a_higher_package():
    """No "unveiler.sim.x" / "unveiler.selectors.y:Z" value in core for importlib to load:
    components are declared beside themselves. Docstrings (string statements) may mention
    higher modules; entry-point group names (no module after them) are not module paths."""
    higher = sorted({name.split(".")[1] for name in module_names() if "." in name} - {"core"})
    pattern = re.compile(rf"\bunveiler\.({'|'.join(higher)})[.:]")
    offenders = []
    for path in (PACKAGE / "core").rglob("*.py"):
        tree = ast.parse(path.read_text())
        documentation = {id(node.value) for node in ast.walk(tree) if isinstance(node, ast.Expr)}
        offenders += [
            f"{path.relative_to(PACKAGE)}:{node.lineno}: {node.value!r}"
            for node in ast.walk(tree)
            if isinstance(node, ast.Constant) and isinstance(node.value, str) and id(node) not in documentation and pattern.search(node.value)
        ]
        offenders += [  # nor a fixed package handed to the import machinery
            f"{path.relative_to(PACKAGE)}:{node.lineno}: imports a constant"
            for node in ast.walk(tree)
            if isinstance(node, ast.Call)
            and getattr(node.func, "attr", getattr(node.func, "id", None)) in ("import_module", "__import__")
            and node.args
            and isinstance(node.args[0], ast.Constant)
        ]
    assert offenders == []


def test_the_import_graph_has_no_cycle():
    modules = module_names()
    graph = {name: unveiler_imports(path, modules) - {name} for name, path in modules.items()}
    done: set[str] = set()

    def visit(name: str, stack: list[str]) -> list[str] | None:
        if name in stack:
            return stack[stack.index(name) :] + [name]
        if name in done:
            return None
        for dep in sorted(graph[name]):
            cycle = visit(dep, [*stack, name])
            if cycle:
                return cycle
        done.add(name)
        return None

    cycles = [cycle for name in sorted(graph) if (cycle := visit(name, []))]
    assert cycles == [], " -> ".join(cycles[0])
