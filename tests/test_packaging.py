"""What pyproject.toml declares against what the code imports and what this environment holds.

Every package that mcgru's modules import (at module level or inside a function) is one of the
project's dependencies or of an extra (gpu, cluster); every package the tests import is one of
those or of the test extra; and each declared bound admits the version installed here, so the
bounds that `make` installs with are the ones the suite ran against.
"""

from __future__ import annotations

import ast
import importlib.metadata
import re
import sys
from pathlib import Path

import pytest
from packaging.requirements import Requirement

tomllib = pytest.importorskip("tomllib")  # Python >= 3.11

REPOSITORY = Path(__file__).resolve().parents[1]
PROJECT = tomllib.loads((REPOSITORY / "pyproject.toml").read_text())["project"]


def _normalised(name: str) -> str:
    return re.sub(r"[-_.]+", "-", name).lower()


def _requirements(extras: tuple[str, ...] = ()) -> list[Requirement]:
    """The project's dependencies and those of `extras`."""
    texts = [*PROJECT["dependencies"], *(t for extra in extras for t in PROJECT["optional-dependencies"][extra])]
    return [Requirement(text) for text in texts]


def _undeclared(folder: Path, local: set[str], declared: set[str]) -> dict[str, list[str]]:
    """{module: files importing it} of the absolute imports under `folder` (the standard library
    and the modules named in `local` left out) that no declared distribution provides (a module
    no installed distribution provides stands for a distribution of its own name)."""
    providers = importlib.metadata.packages_distributions()
    found: dict[str, set[str]] = {}
    for path in folder.rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                names = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0:
                names = [node.module]
            else:
                continue
            for top in {name.partition(".")[0] for name in names} - set(sys.stdlib_module_names) - local:
                found.setdefault(top, set()).add(str(path.relative_to(REPOSITORY)))
    return {module: sorted(files) for module, files in found.items()
            if not {_normalised(d) for d in providers.get(module, [module])} & declared}


def test_every_package_mcgru_imports_is_declared():
    declared = {_normalised(r.name) for r in _requirements(("gpu", "cluster"))}
    undeclared = _undeclared(REPOSITORY / "mcgru", {"mcgru"}, declared)
    assert not undeclared, f"imported but not in pyproject.toml: {undeclared}"
    without = {_normalised(r.name) for r in _requirements(("gpu", "cluster")) if r.name != "pydantic"}
    assert list(_undeclared(REPOSITORY / "mcgru", {"mcgru"}, without)) == ["pydantic"]  # the scan sees one


def test_every_package_the_tests_import_is_declared():
    declared = {_normalised(r.name) for r in _requirements(tuple(PROJECT["optional-dependencies"]))}
    local = {"mcgru", *(path.stem for path in (REPOSITORY / "tests").glob("*.py"))}
    undeclared = _undeclared(REPOSITORY / "tests", local, declared)
    assert not undeclared, f"imported by the tests but not in pyproject.toml: {undeclared}"


def test_the_declared_bounds_admit_what_is_installed():
    """Each requirement of the project and its test extra (where its marker applies) against the
    version this environment has; the major versions mcgru relies on are bounded."""
    refused = []
    for requirement in _requirements(("test",)):
        if requirement.marker is not None and not requirement.marker.evaluate():
            continue
        installed = importlib.metadata.version(requirement.name)
        if not requirement.specifier.contains(installed, prereleases=True):
            refused.append(f"{requirement} (installed {installed})")
    assert not refused, refused
    bounded = {_normalised(r.name): r.specifier for r in _requirements()}
    for name, major in {"lightning": 2, "mlflow": 3, "pydantic": 2, "sqlalchemy": 2}.items():
        assert bounded[name].contains(f"{major}.99") and not bounded[name].contains(f"{major + 1}.0"), name
