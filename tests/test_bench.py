"""`mcgru bench --quick`: runs end to end and writes the JSON with every timing positive."""

from __future__ import annotations

import json

import pytest
import torch

from mcgru import bench
from mcgru.cli import main
from mcgru.models import build_model, cpu_scan


def test_quick_bench_writes_positive_timings(tmp_path, capsys):
    out = tmp_path / "bench.json"
    assert main(["bench", "--quick", "--device", "cpu", "--out", str(out)]) == 0
    results = json.loads(out.read_text())
    assert results["device"] == "cpu" and results["quick"] is True
    rows = results["training_step"]
    assert rows and rows[-1]["threads"] == 1
    assert results["mcgru_scan"] == ("compiled" if cpu_scan.available() else "loop")
    sizes = results["sizes"]
    for row in rows:
        for key in ("mcgru_s", "mcgru_loop_s", "gru_s", "naive_mcgru_s", "sgemm_peak_flops"):
            assert row[key] > 0, key
        assert row["mcgru_over_gru"] == row["mcgru_s"] / row["gru_s"]
        assert row["mcgru_over_loop"] == row["mcgru_s"] / row["mcgru_loop_s"]
        assert row["flops"] == bench.training_flops(sizes["batch"], sizes["steps"], sizes["hidden"], sizes["layers"])
        for name in ("mcgru", "mcgru_loop", "gru"):
            assert row[f"{name}_peak_fraction"] == row["flops"] / row[f"{name}_s"] / row["sgemm_peak_flops"]
    assert set(results["inference"]) == {"linear", "bouc_wen", "column", "frame"}
    for case, entry in results["inference"].items():
        assert entry["status"] == "ok", (case, entry.get("reason"))
        assert entry["surrogate_s_per_response"] > 0 and entry["simulator_s_per_response"] > 0
        assert entry["speedup"] == entry["simulator_s_per_response"] / entry["surrogate_s_per_response"]
    assert results["inference"]["column"]["analysis_status"] == ["ok"]
    printed = capsys.readouterr().out
    assert "mcgru/GRU" in printed and "mcgru/loop" in printed and "roofline" in printed and "bouc_wen" in printed


@pytest.mark.parametrize("batch, steps, hidden, layers", [(3, 5, 4, 2), (2, 7, 5, 3), (1, 1, 3, 1)])
def test_training_flops_count_the_products_that_torch_runs(batch, steps, hidden, layers, monkeypatch):
    """`training_flops` against torch's own count of the matrix products of one forward and
    backward of MC-GRU on the torch loop (FlopCounterMode), which also has the structure channel
    (2·B·S·H forward and as much for its weight gradient per layer) and skips the gradient
    through the recurrent z and r products at t = 0 (nothing before it): 2·B·2H·H per layer."""
    from torch.utils.flop_counter import FlopCounterMode

    from mcgru.models import mcgru as mcgru_module

    monkeypatch.setattr(mcgru_module, "SCAN", "loop")
    net = build_model("mcgru", hidden_size=hidden, num_layers=layers)
    ground_motion, structure = torch.randn(batch, steps, 1), torch.randn(batch, 2)
    with FlopCounterMode(display=False) as counter:
        net(ground_motion, structure).square().sum().backward()
    structure_channel = layers * 2 * (2 * batch * 2 * hidden)
    first_step = layers * 2 * batch * 2 * hidden * hidden
    assert counter.get_total_flops() == (bench.training_flops(batch, steps, hidden, layers)
                                         + structure_channel - first_step)


def test_a_missing_simulator_is_reported_unavailable(monkeypatch):
    real = bench._simulator

    def without_bouc_wen_and_column(name):
        if name in ("bouc_wen", "column"):
            return None, "ModuleNotFoundError: not built"
        return real(name)

    monkeypatch.setattr(bench, "_simulator", without_bouc_wen_and_column)
    results = bench.simulator_seconds_per_response({**bench.QUICK, "sdof_responses": 3})
    assert results["linear"]["status"] == "ok" and results["linear"]["responses"] == 3
    for case in ("bouc_wen", "column"):
        assert results[case] == {"status": "unavailable", "reason": "ModuleNotFoundError: not built"}


def test_bench_refuses_an_unknown_device(tmp_path):
    with pytest.raises(ValueError, match="cpu, cuda"):
        bench.run(tmp_path / "x.json", quick=True, device="tpu")
    assert not (tmp_path / "x.json").exists()


def test_gpu_rows_run_and_compare_the_three_recurrences():
    """`gpu_benchmarks` at quick sizes (it runs on a CPU too): every time positive, the ratios
    consistent, the speed-up over the column taken from the simulator's entry."""
    cases = {"column": {"status": "ok", "simulator_s_per_response": 2.0}}
    gpu = bench.gpu_benchmarks(bench.GPU_QUICK, torch.device("cpu"), cases)
    assert gpu["mcgru_scan"] == ("compiled" if cpu_scan.available() else "loop")  # CPU tensors
    assert [row["precision"] for row in gpu["rows"]] == ["float32", "bf16-mixed"]
    for row in gpu["rows"]:
        assert not [k for k in row if k.endswith("_error")], row
        for name in ("mcgru", "mcgru_loop", "gru"):
            assert row[f"{name}_train_s"] > 0 and row[f"{name}_infer_s"] > 0
        assert row["mcgru_over_gru_train"] == row["mcgru_train_s"] / row["gru_train_s"]
        assert row["speedup_vs_column"] == 2.0 * row["surrogate_responses_per_s"]
    table = bench.format_gpu_table(gpu)
    assert "bf16-mixed" in table and "responses/s" in table
