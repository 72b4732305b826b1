"""The terminal says what happens and nothing else: a smoke `mcgru compare`, run as a user runs it
(its own process, every warning shown), prints Lightning's banner once, no deprecation warning
from mcgru's code, no download bar, a heading per model and a unit after every metric; OpenSees
says nothing as its processes exit; metrics print in the comparison table's units; `make ui`
serves the store it is given."""

from __future__ import annotations

import dataclasses
import logging
import os
import re
import stat
import subprocess
import sys
from pathlib import Path

import optuna
import pytest

import mcgru
from mcgru import tracking, tuning
from mcgru.data import cases
from mcgru.evaluation.metrics import UNITS, metric, metric_lines
from mcgru.platform import terminal
from mcgru.simulate.signature import Response

PACKAGE = Path(mcgru.__file__).resolve().parent
WARNING = re.compile(r"^(?P<path>\S.*?):\d+: (?P<category>\w*Warning): (?P<message>.*)$")
METRIC = re.compile(r"\b(?P<key>[a-z_]+(?:/[a-z0-9_]+)+) +(?P<value>-?\d[\d.]*(?:e[+-]?\d+)?)(?: (?P<unit>\S+))?")
PRINTED_UNITS = {"(-)", "mm", "mm²", "count", "epoch"}
"""Every unit a metric of the bouc_wen case prints in (`mcgru.evaluation.metrics.metric_display`)."""


def printed_metrics(text: str) -> list[re.Match]:
    """Every ``<prefix>/<metric> <number> [unit]`` of the printed lines (names of `UNITS`)."""
    return [m for line in text.splitlines() for m in METRIC.finditer(line)
            if m["key"].rsplit("/", 1)[-1] in UNITS]


def test_a_smoke_compare_prints_one_banner_no_deprecation_no_bar_and_a_unit_after_every_metric(comparison):
    assert comparison.code == 0, comparison.err[-3000:]
    out, err = comparison.printed, comparison.err
    # Lightning's banner once in this one process (it made a Trainer 5 times per model)
    assert err.count("GPU available: ") == 1 and err.count("TPU available: ") == 1
    assert "litlogger" not in out + err
    # no deprecation warning raised at a line of mcgru; the one Lightning raises itself is filtered
    warned = [m.groupdict() for m in map(WARNING.match, err.splitlines()) if m]
    ours = [w for w in warned if Path(w["path"]).resolve().is_relative_to(PACKAGE)]
    assert not ours, ours
    assert "LeafSpec" not in err
    assert "Downloading artifacts" not in out + err
    # which model the lines below are about
    headings = [line for line in out.splitlines() if line.startswith("training ")]
    assert headings == ["training gru on the fixed structure baseline (table2/53) (1 of 3)",
                        "training lstm on the fixed structure baseline (table2/53) (2 of 3)",
                        "training mcgru on the training structures (3 of 3)"]
    # every metric printed (3 per epoch line, 2 epochs per model) carries its unit
    metrics = printed_metrics(out)
    assert len(metrics) >= 3 * 2 * 3
    assert [m.group(0) for m in metrics if m["unit"] not in PRINTED_UNITS] == []
    assert {m["key"]: m["unit"] for m in metrics} == {"train/loss": "(-)", "val/r2": "(-)", "val/mae": "mm"}
    # the UI hint names the store the comparison went to
    assert f"MLflow store sqlite:///{comparison.root}/mlflow.db; in the UI: http://127.0.0.1:5000/#/" in err


def test_the_banner_of_a_gpu_machine_shows_once_and_what_each_fit_did_always():
    once = terminal.OncePerProcess()
    said = ["GPU available: True (cuda), used: True", "TPU available: False, using: 0 TPU cores",
            "LOCAL_RANK: 0 - CUDA_VISIBLE_DEVICES: [0]", "You are using a CUDA device ('NVIDIA H100') that has "
            "Tensor Cores. To properly utilize them, ...", "Using bfloat16 Automatic Mixed Precision (AMP)",
            "💡 Tip: For seamless cloud logging and experiment tracking, try installing [litlogger](...)",
            "`Trainer.fit` stopped: `max_epochs=2` reached."]
    logger = "lightning.pytorch.utilities.rank_zero"
    shown = [m for _ in range(3) for m in said
             if once.filter(logging.LogRecord(logger, logging.INFO, "", 0, m, None, None))]
    assert shown == said[:5] + [said[6]] * 3


def test_opensees_processes_exit_without_a_word(tmp_path):
    """The column's analyses run in worker processes and its properties in the caller: OpenSees
    printed "Process 0 Terminating" as each exited."""
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    simulated = subprocess.run(
        [sys.executable, "-m", "mcgru", "simulate", "column", "--record", "farfield/12a", "--pga", "0.3",
         "--height", "1.6", "--axial-ratio", "0.38", "--out", str(tmp_path / "c.csv")],
        capture_output=True, text=True, timeout=300, env=env)
    assert simulated.returncode == 0, simulated.stderr[-2000:]
    assert (tmp_path / "c.csv").is_file()
    in_process = subprocess.run(
        [sys.executable, "-c", "from mcgru.simulate import column; print(column.properties(1.6, 0.38))"],
        capture_output=True, text=True, timeout=300, env=env)
    assert in_process.returncode == 0 and in_process.stdout.startswith("("), in_process.stderr[-2000:]
    for done in (simulated, in_process):
        assert "Terminating" not in done.stdout + done.stderr


def test_metrics_print_in_the_units_of_the_comparison_table():
    sdof = cases.signature("linear")
    lines = metric_lines({"run_id": "abc", "test/mae": 0.0493101, "test/mse": 2.9e-3, "test/r2": -3.63,
                                   "test/n_samples": 8.0, "best_epoch": 1.0}, sdof)
    assert [line.split() for line in lines] == [
        ["run_id", "abc"], ["test/mae", "49.31", "mm"], ["test/mse", "2900", "mm²"], ["test/r2", "-3.63", "(-)"],
        ["test/n_samples", "8", "count"], ["best_epoch", "1", "epoch"]]
    # another case's responses: MAE and MSE in their unit, per response too
    turned = dataclasses.replace(sdof, responses=(Response("drift", "rad"), Response("rotation", "rad")))
    assert metric("test/mae", 0.02, turned) == "test/mae 0.02 rad"
    assert metric("test/rotation/mse", 4e-4, turned) == "test/rotation/mse 0.0004 rad²"
    assert metric("nearfield/r2", -3.634, sdof, ".3g") == "nearfield/r2 -3.63 (-)"


def test_the_tuning_summary_gives_the_studys_metric_its_unit(tmp_path):
    storage = f"sqlite:///{tmp_path}/optuna.db"
    study = optuna.create_study(study_name="units", storage=storage)
    study.set_user_attr("metric", "val/mae")
    size = optuna.distributions.IntDistribution(4, 64)
    study.add_trial(optuna.trial.create_trial(params={"model.hidden_size": 8},
                                              distributions={"model.hidden_size": size}, value=0.0123))
    head, columns, row = tuning.summary_table("units", storage).splitlines()
    # an unattributed trial: rung 0, its own configuration
    assert "val/mae (mm)" in columns and row.split()[:5] == ["0", "COMPLETE", "0", "0", "12.3"]


def test_make_ui_serves_the_store_it_is_given(comparison, monkeypatch, capsys):
    store = f"sqlite:///{comparison.root}/mlflow.db"
    served = []
    monkeypatch.setattr(os, "execve", lambda path, argv, env: served.append((argv, env)))
    tracking.serve_ui(store)
    [(argv, env)] = served
    assert argv[1:] == ["ui", "--host", "127.0.0.1", "--port", "5000"]
    assert env["MLFLOW_BACKEND_STORE_URI"] == store
    assert env["MLFLOW_DEFAULT_ARTIFACT_ROOT"] == (comparison.root / "artifacts").as_uri()
    experiment = comparison.experiment.experiment_id
    assert capsys.readouterr().out.startswith(f"open http://127.0.0.1:5000/#/experiments/{experiment}/runs?")
    with pytest.raises(ValueError, match="tracking server"):
        tracking.serve_ui("http://host:5000")


def test_serve_ui_puts_no_store_on_the_command_line_and_creates_a_private_store(tmp_path, monkeypatch, capsys):
    """`mlflow ui`'s command line is the process list's: the store (a database password in it)
    goes through its environment; a store the UI creates is readable by its owner only."""
    store = f"sqlite:///{tmp_path}/mlruns/mlflow.db"
    served = []
    monkeypatch.setattr(os, "execve", lambda path, argv, env: served.append((argv, env)))
    tracking.serve_ui(store, port=5123)
    [(argv, env)] = served
    assert not [a for a in argv if str(tmp_path) in a] and argv[-2:] == ["--port", "5123"]
    assert env["MLFLOW_BACKEND_STORE_URI"] == store
    assert capsys.readouterr().out.startswith("open http://127.0.0.1:5123/#/experiments/")
    assert stat.S_IMODE((tmp_path / "mlruns" / "mlflow.db").stat().st_mode) == 0o600
