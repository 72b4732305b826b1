"""Where a training runs: the CPU layout of `trainer.devices: auto` and the effective batch."""

from __future__ import annotations

import pytest

from mcgru.config import TrainerConfig
from mcgru.training import processes


@pytest.mark.parametrize("cores, batch, expected", [
    (2, 32, {"accelerator": "cpu", "devices": 2, "strategy": "ddp_spawn"}),
    (2, 16, {"accelerator": "cpu", "devices": 1, "strategy": "auto"}),  # 16 per process at least
    (16, 64, {"accelerator": "cpu", "devices": 4, "strategy": "ddp_spawn"}),
    (1, 64, {"accelerator": "cpu", "devices": 1, "strategy": "auto"}),
])
def test_devices_auto_on_a_cpu_is_one_process_per_core_keeping_16_samples_each(cores, batch, expected, monkeypatch):
    """(from Python code such as this test: ddp_spawn; the command's own processes: below)"""
    monkeypatch.setattr(processes, "usable_cores", lambda: cores)
    monkeypatch.setattr(processes.torch.cuda, "is_available", lambda: False)
    assert processes.trainer_layout(TrainerConfig(), batch) == expected
    assert processes.trainer_layout(TrainerConfig(accelerator="cpu"), batch) == expected


def test_explicit_devices_and_gpus_keep_lightnings_meaning(monkeypatch):
    monkeypatch.setattr(processes, "usable_cores", lambda: 8)
    given = TrainerConfig(devices=3, strategy="ddp", accelerator="cpu")
    assert processes.trainer_layout(given, 64) == {"accelerator": "cpu", "devices": 3, "strategy": "ddp"}
    assert processes.trainer_layout(TrainerConfig(accelerator="cuda"), 64)["devices"] == 1
    monkeypatch.setattr(processes.torch.cuda, "is_available", lambda: True)
    assert processes.trainer_layout(TrainerConfig(), 64) == {"accelerator": "auto", "devices": 1, "strategy": "auto"}
    # a strategy given with devices auto is kept
    monkeypatch.setattr(processes.torch.cuda, "is_available", lambda: False)
    assert processes.trainer_layout(TrainerConfig(strategy="ddp"), 32)["strategy"] == "ddp"


def test_the_batch_is_split_over_the_processes_or_refused():
    assert processes.batch_per_process(32, 2) == 16 and processes.batch_per_process(5, 1) == 5
    with pytest.raises(ValueError, match=r"data.batch_size = 30 .* 4 processes .*multiple.*\(e.g. 28\)"):
        processes.batch_per_process(30, 4)


def test_usable_cores_counts_this_process_affinity():
    assert 1 <= processes.usable_cores() <= (__import__("os").cpu_count() or 1)


def test_the_mcgru_command_runs_lightnings_ddp_other_callers_ddp_spawn(monkeypatch):
    monkeypatch.setattr(processes, "usable_cores", lambda: 2)
    monkeypatch.setattr(processes.torch.cuda, "is_available", lambda: False)
    assert not processes.started_as_mcgru()  # pytest
    monkeypatch.setattr(processes.sys, "argv", ["/somewhere/.venv/bin/mcgru", "train", "column"])
    monkeypatch.setitem(processes.sys.modules, "__main__", type(processes.sys)("__main__"))  # a script: no spec
    assert processes.started_as_mcgru()
    assert processes.trainer_layout(TrainerConfig(), 32)["strategy"] == "ddp"
