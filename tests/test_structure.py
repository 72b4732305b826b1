"""The package's rooms (docs/architecture.md): every folder of mcgru imports only from the folders
below it, nothing below the command line imports it, and no function runs long. Read from the
source (every import, those inside functions too), nothing imported."""

from __future__ import annotations

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "mcgru"
LAYERS = [
    {"units", "platform", "configs"},
    {"simulate", "models"},
    {"data"},
    {"config"},
    {"evaluation"},
    {"tracking"},
    {"surrogate"},
    {"prediction"},
    {"training"},
    {"comparison", "tuning", "bench", "fragility"},
    {"api", "cli"},
    {"__main__"},
]
"""The rooms, from the ground up: a room imports only rooms of lower floors."""
MAX_FUNCTION_LINES = 80
NUMERIC_KERNELS = {"simulate/bouc_wen.py:simulate"}
"""Vectorised integrators that read best as one piece (at most 100 lines)."""


def room(module: str) -> str:
    """The top-level room of a dotted module name below mcgru: ``mcgru.tracking.store`` -> tracking."""
    return module.split(".")[1]


def imports() -> list[tuple[str, str, str]]:
    """(file, importing room, imported room) of every ``mcgru.*`` import of the package."""
    found = []
    for path in sorted(PACKAGE.rglob("*.py")):
        relative = path.relative_to(PACKAGE)
        own = relative.parts[0].removesuffix(".py")
        for node in ast.walk(ast.parse(path.read_text())):
            names = []
            if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("mcgru.") and not node.level:
                names = [node.module]
            elif isinstance(node, ast.ImportFrom) and node.module == "mcgru":
                names = [f"mcgru.{alias.name}" for alias in node.names]
            elif isinstance(node, ast.Import):
                names = [alias.name for alias in node.names if alias.name.startswith("mcgru.")]
            found += [(str(relative), own, room(name)) for name in names]
    return found


def floor(name: str) -> int:
    return next(i for i, layer in enumerate(LAYERS) if name in layer)


def test_every_room_has_a_floor():
    rooms = {p.name.removesuffix(".py") for p in PACKAGE.iterdir()
             if p.suffix == ".py" or (p / "__init__.py").is_file()}
    assert sorted(rooms - {"__init__"} - set().union(*LAYERS)) == []


def test_each_room_imports_only_from_below_and_nothing_below_the_command_line_imports_it():
    upward = [(file, own, other) for file, own, other in imports()
              if own != other and own != "__init__" and floor(other) >= floor(own)]
    assert upward == []
    assert [file for file, own, other in imports() if other == "cli" and own != "cli" and own != "__main__"] == []


def test_the_top_level_holds_few_modules():
    modules = {p.name for p in PACKAGE.glob("*.py")} - {"__init__.py", "__main__.py", "api.py"}
    assert len(modules) <= 8, sorted(modules)


def test_no_function_runs_long():
    long = []
    for path in sorted(PACKAGE.rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                lines, name = node.end_lineno - node.lineno + 1, f"{path.relative_to(PACKAGE)}:{node.name}"
                if lines > (100 if name in NUMERIC_KERNELS else MAX_FUNCTION_LINES):
                    long.append((name, lines))
    assert long == []
