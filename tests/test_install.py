"""mcgru as an installed package: a wheel, installed outside the checkout, runs from an empty folder,
and a user's own simulator, installed beside it, is a case of every command.

The wheel is built from a copy of this checkout's sources (a ``build/`` folder left in the checkout
would otherwise leak stale files into it) and installed with its dependencies taken from the test
environment (a ``.pth`` file; packages are not downloaded again), into a fresh virtual
environment whose ``mcgru`` is the wheel's alone: the checkout is not on its path. The user's
package and case are the files of docs/adding-a-case.md, as the page shows them.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
import sysconfig
import types
import zipfile
from pathlib import Path

import numpy as np
import pytest

REPOSITORY = Path(__file__).resolve().parents[1]
RECIPE = REPOSITORY / "docs" / "adding-a-case.md"


def _run(command, **kwargs) -> subprocess.CompletedProcess:
    done = subprocess.run(command, capture_output=True, text=True, timeout=600, **kwargs)
    assert done.returncode == 0, f"{command} exited {done.returncode}:\n{done.stdout[-3000:]}\n{done.stderr[-3000:]}"
    return done


def _not_sources(folder: str, names: list[str]) -> set[str]:
    """What a wheel is not built from: git, environments, builds, and at the top the run outputs."""
    skipped = {".git", ".venv", "build", "__pycache__"} | {n for n in names if n.endswith(".egg-info")}
    if Path(folder) == REPOSITORY:
        skipped |= {"data", "mlruns", "runs", "outputs", "dist"}
    return skipped & set(names)


@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    """The mcgru wheel of this checkout, installed into a fresh virtual environment."""
    tmp_path = tmp_path_factory.mktemp("install")
    source = tmp_path / "source"
    shutil.copytree(REPOSITORY, source, ignore=_not_sources)
    dist = tmp_path / "dist"
    _run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q",
          "-w", str(dist), str(source)])
    wheel = next(dist.glob("mcgru-*.whl"))
    venv = tmp_path / "venv"
    _run([sys.executable, "-m", "venv", "--without-pip", str(venv)])
    python = venv / "bin" / "python"
    site = Path(_run([str(python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"]).stdout.strip())
    (site / "test-environment.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")  # the dependencies
    _run([sys.executable, "-m", "pip", "--python", str(python), "install", "--no-deps", "-q", str(wheel)])
    # a fresh extension cache: the compiled CPU scan is built from the wheel's own source
    environment = {key: value for key, value in os.environ.items()
                   if key not in ("PYTHONPATH", "MCGRU_DATA_DIR", "MCGRU_CONFIG_PATH", "MCGRU_HOME",
                                   "MLFLOW_TRACKING_URI")} | {
        "OMP_NUM_THREADS": "1", "TORCH_EXTENSIONS_DIR": str(tmp_path / "extensions")}
    return types.SimpleNamespace(root=tmp_path, wheel=wheel, venv=venv, python=python, site=site,
                                 mcgru=str(venv / "bin" / "mcgru"), environment=environment)


def test_a_wheel_installed_outside_the_checkout_trains_from_an_empty_directory(installed):
    names = zipfile.ZipFile(installed.wheel).namelist()
    for shipped in ("mcgru/configs/train/column.yaml", "mcgru/configs/cases/column.yaml",
                    "mcgru/configs/records.yaml", "mcgru/configs/search_space.yaml",
                    "mcgru/tuning/study.py", "mcgru/models/_cpu_scan.cpp"):
        assert shipped in names
    python, site, environment, tmp_path = installed.python, installed.site, installed.environment, installed.root
    work = tmp_path / "empty"
    work.mkdir()
    where = _run([str(python), "-c",
                  "import mcgru, mcgru.platform.resources as r; print(mcgru.__file__, r.CONFIG_DIR)"],
                 cwd=work, env=environment).stdout
    assert str(REPOSITORY) not in where and str(site) in where
    run = _run([installed.mcgru, "train", "linear", "--preset", "smoke"], cwd=work, env=environment)
    assert "test/r2" in run.stdout
    # MC-GRU trained on the compiled CPU scan, or said in one warning why it fell back to the loop
    scan = _run([str(python), "-c", "from mcgru.models import cpu_scan as c; print(c.available(), c.__file__)"],
                cwd=work, env=environment).stdout.split()
    assert str(site) in scan[1]
    if scan[0] == "True":
        assert list((tmp_path / "extensions").glob("mcgru_cpu_scan_*/*.so"))
    else:
        assert run.stderr.count("MC-GRU runs its torch time loop on the CPU") == 1, run.stderr
    assert any((work / "data").glob("linear-smoke-*.h5")) and (work / "mlruns" / "mlflow.db").is_file()


def recipe_files() -> dict[str, str]:
    """The files docs/adding-a-case.md shows: path -> content (a "`path`:" line, then its block)."""
    found = re.findall(r"^`([\w./-]+)`:\n\n```\w*\n(.*?)^```", RECIPE.read_text(), flags=re.S | re.M)
    return dict(found)


def test_a_simulator_from_outside_mcgru_is_a_case_of_every_command(installed):
    """The recipe's shear building (3 inputs, 3 features, 2 responses, the drifts of both storeys on a
    "storey_height"), installed as a package beside the wheel, with its case in the working
    directory: data, train, predict, compare; and by its import path."""
    files = recipe_files()
    assert set(files) == {"shear-building/shear_building.py", "shear-building/pyproject.toml",
                          "configs/cases/shear2.yaml", "configs/structures/shear2.yaml"}
    code = files["shear-building/shear_building.py"]
    assert len([line for line in code.splitlines() if line.strip()]) <= 60
    project = installed.root / "project"
    for path, content in files.items():
        (project / path).parent.mkdir(parents=True, exist_ok=True)
        (project / path).write_text(content)
    case = project / "configs" / "cases" / "shear2.yaml"
    case.with_name("shear2_by_path.yaml").write_text(
        case.read_text().replace("name: shear2 ", "name: shear_building:SIMULATOR "))
    dist = installed.root / "user-dist"
    _run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w", str(dist),
          str(project / "shear-building")])
    _run([sys.executable, "-m", "pip", "--python", str(installed.python), "install", "--no-deps", "-q",
          str(next(dist.glob("shear_building-*.whl")))])

    def mcgru(*args):
        return _run([installed.mcgru, *args], cwd=project, env=installed.environment).stdout

    built = mcgru("data", "shear2", "--preset", "smoke")
    assert "storey_height m" in built and "peak floor_2 m" in built and "peak drift %" in built
    by_path = mcgru("data", "shear2_by_path", "--preset", "smoke")
    assert by_path.splitlines()[1:-1] == built.splitlines()[1:-1]  # the same data, by the import path

    trained = mcgru("train", "shear2", "--preset", "smoke")
    metrics = dict(line.split(maxsplit=1) for line in trained.splitlines() if line.startswith(("test/", "run_id")))
    assert {"test/r2", "test/floor_1/r2", "test/floor_2/mae", "test/exceed_tp"} <= set(metrics)

    structure = ["--mass", "3e5", "--stiffness", "1.2e8", "--input", "storey_height=3.2"]
    predicted = mcgru("predict", metrics["run_id"], "--record", "farfield/12a", "--pga", "0.3", *structure,
                      "--out", "mine.csv")
    assert ("floor_1: peak |x|" in predicted and "floor_2: peak |x|" in predicted
            and "drift (floor_1 / storey_height, floor_2 - floor_1 / storey_height)" in predicted)
    table = np.loadtxt(project / "mine.csv", delimiter=",", skiprows=1)
    assert (project / "mine.csv").read_text().startswith(
        "time_s,ground_acceleration_m_s2,floor_1_m,floor_1_m_lo,floor_1_m_hi,floor_2_m,floor_2_m_lo,floor_2_m_hi")
    assert table.shape == (1500, 8) and np.isfinite(table).all()  # each floor with its band
    refused = subprocess.run([installed.mcgru, "predict", metrics["run_id"], "--record", "farfield/12a", "--pga",
                              "0.3", "--mass", "3e5", "--stiffness", "1.2e8", "--out", "x.csv"],
                             cwd=project, env=installed.environment, capture_output=True, text=True, timeout=600)
    assert refused.returncode == 2 and "--storey-height" in refused.stderr

    compared = mcgru("compare", "shear2", "--preset", "smoke")
    assert "MAE (mm)" in compared and {"gru", "lstm", "mcgru"} <= set(compared.split())
