"""scripts/gpu_check.py --dry-run: the one-shot GPU check runs end to end on a CPU (interpreter).

It guards the script that a session with a GPU runs once, under a tight device budget: every
phase must run and its checks pass at tiny sizes (the speed criteria are not judged on a CPU).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


@pytest.mark.slow
def test_gpu_check_dry_run_passes_every_correctness_check(tmp_path):
    pytest.importorskip("triton", reason="the dry run runs the kernels in Triton's interpreter")
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"}
    result = subprocess.run(
        [sys.executable, str(ROOT / "scripts" / "gpu_check.py"), "--dry-run", "--out", str(tmp_path),
         "--skip", "bench"], capture_output=True, text=True, timeout=600, env=env, cwd=ROOT)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    report = json.loads((tmp_path / "gpu_check.json").read_text())
    assert set(report["seconds"]) == {"correctness", "ddp", "sweep"}
    assert report["failures"] == [] and len(report["checks"]) > 40
    assert [row for row in report["sweep"]["rows"] if "error" not in row]
