"""mcgru as an installed package: a wheel, installed outside the checkout, runs from an empty folder.

The wheel is built from a copy of this checkout's sources (a ``build/`` folder left in the checkout
would otherwise leak stale files into it) and installed with its dependencies taken from the test
environment (a ``.pth`` file; packages are not downloaded again), into a fresh virtual
environment whose ``mcgru`` is the wheel's alone: the checkout is not on its path.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

REPOSITORY = Path(__file__).resolve().parents[1]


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


def test_a_wheel_installed_outside_the_checkout_trains_from_an_empty_directory(tmp_path):
    source = tmp_path / "source"
    shutil.copytree(REPOSITORY, source, ignore=_not_sources)
    dist = tmp_path / "dist"
    _run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q",
          "-w", str(dist), str(source)])
    wheel = next(dist.glob("mcgru-*.whl"))
    names = zipfile.ZipFile(wheel).namelist()
    for shipped in ("mcgru/configs/train/column.yaml", "mcgru/configs/cases/column.yaml",
                    "mcgru/configs/records.yaml", "mcgru/configs/search_space.yaml",
                    "mcgru/tuning/study.py", "mcgru/models/_cpu_scan.cpp"):
        assert shipped in names

    venv = tmp_path / "venv"
    _run([sys.executable, "-m", "venv", "--without-pip", str(venv)])
    python = venv / "bin" / "python"
    site = Path(_run([str(python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"]).stdout.strip())
    (site / "test-environment.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")  # the dependencies
    _run([sys.executable, "-m", "pip", "--python", str(python), "install", "--no-deps", "-q", str(wheel)])

    work = tmp_path / "empty"
    work.mkdir()
    # a fresh extension cache: the compiled CPU scan is built from the wheel's own source
    environment = {key: value for key, value in os.environ.items()
                   if key not in ("PYTHONPATH", "MCGRU_DATA_DIR")} | {
        "OMP_NUM_THREADS": "1", "TORCH_EXTENSIONS_DIR": str(tmp_path / "extensions")}
    where = _run([str(python), "-c", "import mcgru, mcgru.resources as r; print(mcgru.__file__, r.CONFIG_DIR)"],
                 cwd=work, env=environment).stdout
    assert str(REPOSITORY) not in where and str(site) in where
    run = _run([str(venv / "bin" / "mcgru"), "train", "linear", "--preset", "smoke"], cwd=work, env=environment)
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
