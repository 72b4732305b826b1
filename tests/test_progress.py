"""Progress: `mcgru train` without a terminal prints one line per epoch whose numbers are the
ones MLflow logged; the run's ETA is the epochs left (of this process) at the mean epoch time,
capped by what is left of max_time; a skipped validation is said, other DDP ranks print nothing."""

from __future__ import annotations

import os
import re
import subprocess
import sys
import types
from datetime import timedelta
from pathlib import Path
from unittest import mock

import torch
from lightning.pytorch.callbacks import Timer
from mlflow.tracking import MlflowClient

from mcgru.data import cases
from mcgru.evaluation import metrics as keys
from mcgru.training.progress import EpochLine, RunClock, eta_seconds, format_duration

LINE = re.compile(r"epoch +(\d+)/(\d+)  train/loss (\S+) \(-\)  val/r2 (\S+) \(-\)  val/mae (\S+) mm  "
                  r"elapsed (\d+m\d\ds)  eta (\d+m\d\ds)")


def test_eta_is_the_epochs_left_at_the_mean_epoch_time_capped_by_max_time():
    assert eta_seconds(120.0, 4, 40) == 36 * 30.0
    assert eta_seconds(120.0, 4, 40, time_left=600.0) == 600.0
    assert eta_seconds(120.0, 4, 40, time_left=5000.0) == 1080.0
    assert eta_seconds(120.0, 4, 40, time_left=-3.0) == 0.0  # max_time already passed
    assert eta_seconds(90.0, 3, 3) == 0.0
    assert [format_duration(s) for s in (0, 59.6, 1080, 3725.4)] == ["0m00s", "1m00s", "18m00s", "1h02m05s"]


class SingleDeviceStrategy:
    """Stands for Lightning's strategy of that name (the plan line prints the class name)."""


def fake_trainer(**fields):
    return types.SimpleNamespace(**{"max_epochs": 40, "callbacks": [], "is_global_zero": True,
                                    "sanity_checking": False, "num_training_batches": 94, "world_size": 1,
                                    "train_dataloader": types.SimpleNamespace(batch_size=16),
                                    "strategy": SingleDeviceStrategy(), **fields})


def column_module():
    """Stands for a module trained on the column: its responses are in metres (shown as mm)."""
    return types.SimpleNamespace(signature=cases.signature("column"))


def test_a_resumed_run_times_only_the_epochs_of_this_process():
    """Resumed at epoch 10 of 40: 2 epochs in 60 s leave 28 epochs of 30 s (not 12 in 60 s)."""
    clock = RunClock()
    with mock.patch("time.monotonic", return_value=1000.0):
        clock.start(fake_trainer(current_epoch=10))
    with mock.patch("time.monotonic", return_value=1060.0):
        assert clock.eta(fake_trainer(), 10) is None
        assert clock.eta(fake_trainer(), 12) == "14m00s"
        capped = fake_trainer(callbacks=[Timer(duration=timedelta(minutes=5))])
        assert clock.eta(capped, 12) == "5m00s (max_time)"


def test_an_epoch_without_validation_says_so_and_other_ranks_print_nothing(capsys):
    line = EpochLine()
    with mock.patch("time.monotonic", return_value=0.0):
        line.on_train_start(fake_trainer(current_epoch=0), None)
    metrics = {keys.TRAIN_LOSS: torch.tensor(0.01234), keys.VAL_R2: torch.tensor(0.85),
               keys.VAL_MAE: torch.tensor(2e-3)}
    with mock.patch("time.monotonic", return_value=312.0):
        line.on_validation_end(fake_trainer(current_epoch=1), None)  # validated at the 2nd epoch only
        line.on_train_epoch_end(fake_trainer(current_epoch=2, callback_metrics=metrics), None)
        other_rank = fake_trainer(current_epoch=2, callback_metrics=metrics, is_global_zero=False)
        line.on_train_epoch_end(other_rank, None)
    assert capsys.readouterr().out == (
        "fit: epochs 1-40 of 94 steps, 1 process x 16 samples per step (SingleDeviceStrategy)\n"
        "epoch  3/40  train/loss 0.01234 (-)  val not run this epoch  elapsed 5m12s  eta 1h04m08s\n")


def test_a_named_run_leads_its_lines_with_its_name(capsys):
    """Two tuning workers print into one terminal: each trial's lines carry its run's name."""
    line = EpochLine("column-mcgru-quick-trial-3")
    with mock.patch("time.monotonic", return_value=0.0):
        line.on_train_start(fake_trainer(current_epoch=0), None)
    metrics = {keys.TRAIN_LOSS: torch.tensor(0.5), keys.VAL_R2: torch.tensor(0.25),
               keys.VAL_MAE: torch.tensor(4e-3)}
    with mock.patch("time.monotonic", return_value=30.0):
        line.on_validation_end(fake_trainer(current_epoch=0), None)
        line.on_train_epoch_end(fake_trainer(current_epoch=0, callback_metrics=metrics), column_module())
    first, second = capsys.readouterr().out.splitlines()
    assert first.startswith("column-mcgru-quick-trial-3  fit: epochs 1-40 of 94 steps")
    assert second == ("column-mcgru-quick-trial-3  epoch  1/40  train/loss 0.5 (-)  val/r2 0.250 (-)  val/mae 4 mm  "
                      "elapsed 0m30s  eta 19m30s")


def test_train_without_a_terminal_prints_one_line_per_epoch_with_the_logged_numbers(tmp_path):
    """... and ends with the run id, the test metrics in their units, the checkpoint's paths and
    the run's address in the UI of its own store."""
    store = f"sqlite:///{tmp_path}/mlflow.db"
    done = subprocess.run(
        [sys.executable, "-m", "mcgru", "train", "linear", "--preset", "smoke", "--max-epochs", "3",
         "--set", f"data.data_dir={tmp_path / 'data'}", "--set", f"tracking.tracking_uri={store}"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, timeout=300,
        env={**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"})
    assert done.returncode == 0, done.stderr[-3000:]
    assert ("fit: epochs 1-3 of " in done.stdout
            and " steps, 1 process x 4 samples per step (SingleDeviceStrategy)" in done.stdout)
    lines = [line for line in done.stdout.splitlines() if line.startswith("epoch")]
    parsed = [LINE.fullmatch(line) for line in lines]
    assert all(parsed), lines
    assert [(m[1], m[2]) for m in parsed] == [("1", "3"), ("2", "3"), ("3", "3")]
    run_id = done.stdout.split("run_id")[1].split()[0]
    client = MlflowClient(store)
    epoch_at = {m.step: int(m.value) for m in client.get_metric_history(run_id, "epoch")}

    def logged(key):
        return {epoch_at[m.step]: m.value for m in client.get_metric_history(run_id, key)}

    r2, mae, loss = logged(keys.VAL_R2), logged(keys.VAL_MAE), logged(keys.TRAIN_LOSS)
    for epoch, match in enumerate(parsed):
        assert float(match[4]) == round(r2[epoch], 3)
        assert match[5] == f"{mae[epoch] * 1e3:.3g}" and match[3] == f"{loss[epoch]:.4g}"

    # the end: the run's test metrics with their units, both copies of its checkpoint, its address
    run = client.get_run(run_id)
    printed = {line.split()[0]: line.split()[1:] for line in done.stdout.splitlines()[-50:] if line.strip()}
    assert printed[keys.TEST_MAE] == [f"{run.data.metrics[keys.TEST_MAE] * 1e3:.4g}", "mm"]
    assert printed[keys.TEST_MSE] == [f"{run.data.metrics[keys.TEST_MSE] * 1e6:.4g}", "mm²"]
    assert printed[keys.TEST_R2] == [f"{run.data.metrics[keys.TEST_R2]:.4g}", "(-)"]
    assert printed["checkpoint"] == [str(tmp_path / "checkpoints" / run_id / "best.pt")]
    assert Path(printed["checkpoint"][0]).is_file()
    assert printed["run"] == ["artifact", f"{run.info.artifact_uri}/checkpoint/best.pt"]
    assert Path(printed["run"][1].removeprefix("file://")).is_file()
    assert (f"MLflow store {store}; in the UI: http://127.0.0.1:5000/#/experiments/"
            f"{run.info.experiment_id}/runs/{run_id}") in done.stderr
