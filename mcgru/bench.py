"""`make bench`: training-step time of MC-GRU vs `torch.nn.GRU` with a roofline, surrogate vs
simulator per response.

Training step = forward + MSE backward + Adam step on one batch [B, T, 1] (B = 32, T = 1500,
hidden 64, 2 layers: the column's paper-scale training), median of several repeats after
warm-up, for
- `mcgru`: what `MCGRU` runs on this device (on a CPU the compiled scan of
  `mcgru.models.cpu_scan`, on CUDA the Triton scan),
- `mcgru_loop`: the same network on the torch loop (`mcgru.models.mcgru.SCAN = "loop"`),
- `gru`: `torch.nn.GRU` of the same hidden size and layers (oneDNN on a CPU, cuDNN on a GPU),
- `naive_mcgru`: eq. 2-6 one step at a time under autograd (`mcgru.models.reference`: the
  straightforward formulation, and the reference the tests hold the fast one to).
On a CPU it runs with torch's default thread count and with one thread, after
`mcgru.training.memory.keep_freed_memory` (as `train` does). Times are medians of
`torch.utils.benchmark.Timer` measurements (which synchronise CUDA).

Roofline: `training_flops` counts the matrix products of a step from the sizes (the same count
for MC-GRU and a GRU: three gates of H units each); the peak is the same process's float32
matrix product `sgemm_peak_flops` at 2048 x 2048 x 2048 with the same threads; each model's
fraction of peak is its FLOPs per second over that peak.

Inference per response: the surrogate's forward pass over a batch divided by its size, against
every built-in simulator (`mcgru.simulate.BUILT_IN`) on its example structures; a simulator
that cannot be imported is reported "unavailable".

Start-up: the wall time of `mcgru --help` and `mcgru train --help` as new processes
(`python -m mcgru`, the interpreter's start and every import included), median of the repeats:
what a user waits for before any work (the goal for `mcgru --help`: at most 1 s).

On CUDA `gpu_benchmarks` adds the GPU rows (key "gpu" of bench.json): training step and
inference at B = 64, T = 1500, hidden 64, 2 layers in float32 and bf16-mixed for MC-GRU (the
fused Triton scan), MC-GRU's torch loop and cuDNN's nn.GRU, and MC-GRU's responses per second
at a batch of 1024 against the OpenSees column's seconds per analysis.
"""

from __future__ import annotations

import functools
import json
import platform
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Callable

import numpy as np
import torch
import torch.utils.benchmark as benchmark
from torch import nn

from mcgru import simulate
from mcgru.data.groundmotions import DT
from mcgru.models import build_model
from mcgru.models.reference import reference_forward
from mcgru.training import memory
from mcgru.units import G

FULL = dict(batch=32, steps=1500, hidden=64, layers=2, repeats=5, warmup=1,
            sdof_responses=1000, column_analyses=2, surrogate_batch=64, gemm=2048)
QUICK = dict(batch=4, steps=50, hidden=8, layers=2, repeats=2, warmup=1,
             sdof_responses=20, column_analyses=1, surrogate_batch=20, gemm=256)
"""Sizes of a full (paper-sized) and a quick (seconds-long) run; `gemm`: the side of the
square matrix product that measures the peak."""


def _naive(network: nn.Module) -> nn.Module:
    """``network`` (an MC-GRU) computed by `mcgru.models.reference.reference_forward`."""
    network.forward = functools.partial(reference_forward, network)
    return network


def _synchronize(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _median_seconds(runs: dict[str, Callable[[], object]], repeats: int, warmup: int,
                    device: torch.device) -> dict[str, float]:
    """Median wall time of each callable (`torch.utils.benchmark.Timer`, which synchronises CUDA),
    over ``repeats`` timed runs after ``warmup`` untimed ones."""
    seconds = {}
    for name, run in runs.items():
        for _ in range(warmup):
            run()
        _synchronize(device)
        timer = benchmark.Timer(stmt="run()", globals={"run": run}, num_threads=torch.get_num_threads())
        seconds[name] = statistics.median(timer.timeit(1).mean for _ in range(repeats))
    return seconds


def training_step_seconds(sizes: dict, device: torch.device, seed: int = 0) -> dict[str, float]:
    """Median seconds of one Adam training step for mcgru, mcgru_loop, gru and naive_mcgru."""
    generator = torch.Generator().manual_seed(seed)
    shape = (sizes["batch"], sizes["steps"], 1)
    ground_motion = torch.rand(shape, generator=generator).mul(2).sub(1).to(device)
    structure = torch.rand(sizes["batch"], 2, generator=generator).mul(2).sub(1).to(device)
    target = torch.rand(shape, generator=generator).mul(2).sub(1).to(device)
    networks = {name: _network(name, sizes, device) for name in ("mcgru", "mcgru_loop", "gru")}
    networks["naive_mcgru"] = _naive(build_model("mcgru", hidden_size=sizes["hidden"], num_layers=sizes["layers"]))
    steps = {name: _training_step(network.to(device).train(), ground_motion, structure, target)
             for name, network in networks.items()}
    return _median_seconds(steps, sizes["repeats"], sizes["warmup"], device)


def training_flops(batch: int, steps: int, hidden: int, layers: int, inputs: int = 1, outputs: int = 1) -> int:
    """Floating-point operations of the matrix products of one training step (forward and
    backward; 2 per multiply-add) of a 3-gate recurrent network, MC-GRU or GRU alike.

    Per layer, N = batch x steps rows, I its input size (``inputs``, then ``hidden``):
    the input projection 2·N·I·3H forward, the same for its weight gradient and, above the
    first layer, for its input's gradient; the recurrent products 2·N·H·3H forward, as much for
    the gradient through them and as much for their weight gradients. The head adds
    2·N·H·O forward, weight gradient and input gradient. The structure channel (B·S·H) and the
    elementwise gate arithmetic are left out.
    """
    rows, gates = batch * steps, 3 * hidden
    flops = 0
    for layer in range(layers):
        width = inputs if layer == 0 else hidden
        flops += 2 * rows * width * gates * (3 if layer > 0 else 2)  # forward, weight grad, input grad
        flops += 3 * 2 * rows * hidden * gates  # recurrent: forward, grad through, weight grads
    return flops + 3 * 2 * rows * hidden * outputs


def sgemm_peak_flops(size: int, device: torch.device, repeats: int = 5) -> float:
    """float32 FLOP/s of one square matrix product of side ``size`` on ``device`` (torch.mm:
    MKL / oneDNN on a CPU, cuBLAS on CUDA) with torch's current threads, the best of ``repeats``."""
    generator = torch.Generator().manual_seed(0)
    a, b = (torch.randn(size, size, generator=generator).to(device) for _ in range(2))
    timer = benchmark.Timer(stmt="torch.mm(a, b)", globals={"torch": torch, "a": a, "b": b},
                            num_threads=torch.get_num_threads())
    timer.timeit(1)  # warm-up
    return 2 * size ** 3 / min(timer.timeit(1).mean for _ in range(repeats))


def _training_step(network: nn.Module, ground_motion, structure, target) -> Callable[[], None]:
    """One MSE + Adam step of `network` on the fixed batch, as a callable."""
    optimizer = torch.optim.Adam(network.parameters(), lr=1e-3)

    def step():
        optimizer.zero_grad(set_to_none=True)
        loss = nn.functional.mse_loss(network(ground_motion, structure), target)
        loss.backward()
        optimizer.step()

    return step


def surrogate_seconds_per_response(sizes: dict, device: torch.device) -> float:
    """Seconds per response of MC-GRU inference (no gradients) on one batch of T steps."""
    network = build_model("mcgru", hidden_size=sizes["hidden"], num_layers=sizes["layers"])
    network.to(device).eval()
    batch = sizes["surrogate_batch"]
    ground_motion = torch.zeros(batch, sizes["steps"], 1, device=device).uniform_(-1, 1)
    structure = torch.zeros(batch, 2, device=device).uniform_(-1, 1)

    def infer():
        with torch.inference_mode():
            network(ground_motion, structure)

    return _median_seconds({"mcgru": infer}, sizes["repeats"], sizes["warmup"], device)["mcgru"] / batch


def ground_motions(n: int, steps: int, pga_g: float,
                   rng: np.random.Generator) -> tuple[np.ndarray, str]:
    """[n, steps] accelerations (m/s²) at `pga_g`: far-field records if available, else noise."""
    try:
        from mcgru.data.groundmotions import load_set

        records = load_set("farfield").acceleration  # [n_records, 1500] at 1 g
        source = "FEMA P695 far-field records"
        if records.shape[1] < steps:
            raise ValueError("records shorter than the benchmark's sequences")
        rows = records[np.arange(n) % records.shape[0], :steps] * pga_g
        return rows, source
    except (ImportError, OSError, ValueError) as err:
        from scipy.signal import butter, sosfiltfilt

        sos = butter(4, (0.1, 10.0), btype="bandpass", fs=1 / DT, output="sos")
        noise = sosfiltfilt(sos, rng.standard_normal((n, steps)), axis=1)
        noise *= pga_g * G / np.abs(noise).max(axis=1, keepdims=True)
        return noise, f"band-limited noise 0.1-10 Hz ({type(err).__name__}: {err})"


def _simulator(name: str):
    """The registered simulator `name`, or the reason it cannot be used."""
    try:
        return simulate.get(name), None
    except Exception as err:  # noqa: BLE001 — any import failure means "unavailable"
        return None, f"{type(err).__name__}: {err}"


def simulator_seconds_per_response(sizes: dict, seed: int = 0) -> dict[str, dict]:
    """Per registered simulator: seconds per response (or status "unavailable").

    Each runs its `examples` structures (cycled) at its `example_pga_g` through `simulate_iter`:
    ``sdof_responses`` rows in one call for batched simulators, ``column_analyses`` analyses on
    one worker process otherwise (its start is part of the time); an analysis that stops early
    (collapse) shows in ``analysis_status``.
    """
    rng = np.random.default_rng(seed)
    results = {}
    for name in simulate.BUILT_IN:
        simulator, reason = _simulator(name)
        if simulator is None:
            results[name] = {"status": "unavailable", "reason": reason}
            continue
        n = sizes["sdof_responses"] if simulator.batched else sizes["column_analyses"]
        ag, source = ground_motions(n, sizes["steps"], simulator.example_pga_g, rng)
        structure = {k: np.resize(np.asarray(v, dtype=np.float64), n) for k, v in simulator.examples.items()}
        options = {} if simulator.batched else {"workers": 1}
        start = time.perf_counter()
        statuses = [status for _, _, status, _ in simulator.simulate_iter(ag, DT, **structure, **options)]
        elapsed = time.perf_counter() - start
        results[name] = {"status": "ok", "simulator_s_per_response": elapsed / n,
                         "responses": n, "steps": sizes["steps"], "ground_motions": source}
        if not simulator.batched:
            results[name]["analysis_status"] = statuses
    return results


STARTUP_COMMANDS = (("--help",), ("train", "--help"))
"""The command lines whose start-up `startup_seconds` times."""


def startup_seconds(repeats: int) -> dict[str, float]:
    """{"mcgru --help": s, ...}: median wall seconds of each of `STARTUP_COMMANDS` run as a new
    process (`python -m mcgru`), after one untimed run (the file cache warm)."""
    seconds = {}
    for args in STARTUP_COMMANDS:
        command = [sys.executable, "-m", "mcgru", *args]
        subprocess.run(command, capture_output=True, check=True)
        times = []
        for _ in range(repeats):
            start = time.perf_counter()
            subprocess.run(command, capture_output=True, check=True)
            times.append(time.perf_counter() - start)
        seconds[" ".join(["mcgru", *args])] = statistics.median(times)
    return seconds


def run(out: str | Path = "bench.json", *, quick: bool = False, device: str | None = None) -> dict:
    """Run every benchmark, print a side-by-side table, write the results to `out` (JSON).

    Args:
        out: path of the JSON file written.
        quick: small sizes (seconds) instead of the paper's B = 64, T = 1500.
        device: "cpu" or "cuda"; default cuda when available.

    Raises:
        ValueError: unknown device, or cuda requested without a CUDA device.
    """
    if device is None:
        device = "cuda" if torch.cuda.is_available() else "cpu"
    if device not in ("cpu", "cuda"):
        raise ValueError(f"device must be one of cpu, cuda, got {device!r}")
    if device == "cuda" and not torch.cuda.is_available():
        raise ValueError("device 'cuda' requested but torch.cuda.is_available() is False; valid: cpu")
    sizes = QUICK if quick else FULL
    torch_device = torch.device(device)
    memory.keep_freed_memory()  # as a training does: every step reuses the last one's blocks
    default_threads = torch.get_num_threads()
    thread_counts = [default_threads, 1] if device == "cpu" and default_threads > 1 else [default_threads]
    flops = training_flops(sizes["batch"], sizes["steps"], sizes["hidden"], sizes["layers"])
    training = []
    try:
        for threads in thread_counts:
            torch.set_num_threads(threads)
            seconds = training_step_seconds(sizes, torch_device)
            peak = sgemm_peak_flops(sizes["gemm"], torch_device)
            training.append({"threads": threads, **{f"{k}_s": v for k, v in seconds.items()},
                             "mcgru_over_loop": seconds["mcgru"] / seconds["mcgru_loop"],
                             "mcgru_over_gru": seconds["mcgru"] / seconds["gru"],
                             "naive_mcgru_over_gru": seconds["naive_mcgru"] / seconds["gru"],
                             "flops": flops, "sgemm_peak_flops": peak,
                             **{f"{k}_peak_fraction": flops / v / peak for k, v in seconds.items()
                                if k != "naive_mcgru"}})
    finally:
        torch.set_num_threads(default_threads)
    surrogate = surrogate_seconds_per_response(sizes, torch_device)
    cases = simulator_seconds_per_response(sizes)
    for entry in cases.values():
        entry["surrogate_s_per_response"] = surrogate
        if entry["status"] == "ok":
            entry["speedup"] = entry["simulator_s_per_response"] / surrogate
    gpu = gpu_benchmarks(GPU_QUICK if quick else GPU_FULL, torch_device, cases) \
        if device == "cuda" else None
    results = {
        "device": device,
        "device_name": _device_name(torch_device),
        "torch": torch.__version__,
        "quick": quick,
        "sizes": {k: sizes[k] for k in ("batch", "steps", "hidden", "layers", "repeats",
                                         "surrogate_batch", "gemm")},
        "mcgru_scan": _scan_name(torch_device, sizes["hidden"]),
        "training_step": training,
        "inference": cases,
        "startup_s": startup_seconds(sizes["repeats"]),
    }
    if gpu is not None:
        results["gpu"] = gpu
    print(format_table(results))
    Path(out).write_text(json.dumps(results, indent=2) + "\n")
    print(f"\nwritten {out}")
    return results


def _device_name(device: torch.device) -> str:
    if device.type == "cuda":
        return torch.cuda.get_device_name(device)
    return platform.processor() or platform.machine()


def format_table(results: dict) -> str:
    """The benchmark results as a readable text table."""
    s = results["sizes"]
    rows = results["training_step"]
    lines = [f"training step (forward + backward + Adam), B = {s['batch']}, T = {s['steps']}, "
             f"hidden {s['hidden']}, {s['layers']} layers, {results['device']} "
             f"({results['device_name']}), torch {results['torch']}, median of {s['repeats']}; "
             f"mcgru = MC-GRU on its {results['mcgru_scan']} scan, loop = on the torch loop",
             f"  {'threads':>7}  {'mcgru [s]':>9}  {'loop [s]':>9}  {'nn.GRU [s]':>10}  {'naive [s]':>9}  "
             f"{'mcgru/loop':>10}  {'mcgru/GRU':>9}  {'naive/GRU':>9}"]
    for row in rows:
        lines.append(f"  {row['threads']:>7}  {row['mcgru_s']:>9.4f}  {row['mcgru_loop_s']:>9.4f}  "
                     f"{row['gru_s']:>10.4f}  {row['naive_mcgru_s']:>9.4f}  {row['mcgru_over_loop']:>10.3f}  "
                     f"{row['mcgru_over_gru']:>9.3f}  {row['naive_mcgru_over_gru']:>9.2f}")
    lines += ["", f"roofline: {rows[0]['flops'] / 1e9:.2f} GFLOP of matrix products per step (from the sizes); "
              f"peak = torch.mm {s['gemm']}^3 float32 in the same run",
              f"  {'threads':>7}  {'peak GFLOP/s':>12}  {'mcgru':>7}  {'loop':>7}  {'nn.GRU':>7}   (fraction of peak)"]
    for row in rows:
        lines.append(f"  {row['threads']:>7}  {row['sgemm_peak_flops'] / 1e9:>12.1f}  "
                     f"{row['mcgru_peak_fraction']:>7.3f}  {row['mcgru_loop_peak_fraction']:>7.3f}  "
                     f"{row['gru_peak_fraction']:>7.3f}")
    lines += ["", f"inference per response (surrogate: MC-GRU forward on {s['surrogate_batch']} "
              "responses / their number)",
              f"  {'case':<9}  {'simulator [s]':>13}  {'surrogate [s]':>13}  {'speed-up':>9}  notes"]
    for case, entry in results["inference"].items():
        surrogate = f"{entry['surrogate_s_per_response']:>13.3e}"
        if entry["status"] != "ok":
            lines.append(f"  {case:<9}  {'unavailable':>13}  {surrogate}  {'-':>9}  {entry['reason']}")
            continue
        notes = f"{entry['responses']} x {entry['steps']} steps, {entry['ground_motions']}"
        if "analysis_status" in entry:
            notes += f", analyses: {', '.join(entry['analysis_status'])}"
        lines.append(f"  {case:<9}  {entry['simulator_s_per_response']:>13.3e}  {surrogate}  "
                     f"{entry['speedup']:>9.3g}  {notes}")
    lines += ["", f"start-up (a new process, median of {s['repeats']}; goal for mcgru --help: <= 1 s)"]
    lines += [f"  {command:<20}  {seconds:.3f} s" for command, seconds in results["startup_s"].items()]
    if "gpu" in results:
        lines += ["", format_gpu_table(results["gpu"])]
    return "\n".join(lines)


# --- GPU rows (`make bench` on a CUDA machine): the fused scan against cuDNN and the loop ------

GPU_FULL = dict(batch=64, steps=1500, hidden=64, layers=2, repeats=5, warmup=2,
                surrogate_batch=1024)
GPU_QUICK = dict(batch=4, steps=50, hidden=8, layers=2, repeats=2, warmup=1, surrogate_batch=32)
"""Sizes of the GPU rows: the issue's B = 64, T = 1500, hidden 64, 2 layers; batch 1024 for the
surrogate's throughput (GPU_QUICK: seconds, for tests)."""
GPU_PRECISIONS = {"float32": None, "bf16-mixed": torch.bfloat16}
"""Lightning's precision name -> autocast dtype (None: no autocast)."""


def gpu_benchmarks(sizes: dict, device: torch.device, cases: dict | None = None) -> dict:
    """Per precision (float32, bf16-mixed): training step and inference seconds of
    `mcgru` (what MCGRU runs on `device`: the fused Triton scan on CUDA), `mcgru_loop` (the
    torch loop, `SCAN = "loop"`) and `gru` (nn.GRU: cuDNN on CUDA) at B, T of `sizes`;
    MC-GRU responses per second at `surrogate_batch`, and its speed-up over the column
    simulator's seconds per analysis taken from `cases` (`simulator_seconds_per_response`).
    A model that fails records its error instead of its time. Runs on a CPU too (for tests).
    """
    scan = _scan_name(device, sizes["hidden"])
    column = next((entry for name, entry in (cases or {}).items()
                   if name in simulate.BUILT_IN and not simulate.get(name).batched), {})
    rows = []
    for precision, dtype in GPU_PRECISIONS.items():
        row = {"precision": precision}
        for name in ("mcgru", "mcgru_loop", "gru"):
            try:
                row[f"{name}_train_s"], row[f"{name}_infer_s"] = _timed_model(
                    name, sizes, device, dtype)
            except Exception as err:  # noqa: BLE001 — a row's failure is a result, not a crash
                row[f"{name}_error"] = f"{type(err).__name__}: {err}"
        for key in ("train", "infer"):
            if f"mcgru_{key}_s" in row and f"gru_{key}_s" in row:
                row[f"mcgru_over_gru_{key}"] = row[f"mcgru_{key}_s"] / row[f"gru_{key}_s"]
            if f"mcgru_{key}_s" in row and f"mcgru_loop_{key}_s" in row:
                row[f"loop_over_mcgru_{key}"] = row[f"mcgru_loop_{key}_s"] / row[f"mcgru_{key}_s"]
        try:
            seconds = _surrogate_batch_seconds(sizes, device, dtype)
            row["surrogate_responses_per_s"] = sizes["surrogate_batch"] / seconds
            if column.get("status") == "ok":
                row["speedup_vs_column"] = (column["simulator_s_per_response"]
                                            * row["surrogate_responses_per_s"])
        except Exception as err:  # noqa: BLE001
            row["surrogate_error"] = f"{type(err).__name__}: {err}"
        rows.append(row)
    return {"sizes": dict(sizes), "mcgru_scan": scan, "device_name": _device_name(device),
            "column_s_per_analysis": column.get("simulator_s_per_response"), "rows": rows}


def _scan_name(device: torch.device, hidden: int) -> str:
    """Which scan `MCGRU` runs for tensors on ``device``: "compiled", "triton" or "loop"."""
    from mcgru.models import cpu_scan, fused_scan
    from mcgru.models import mcgru as mcgru_module

    probe = torch.empty(1, 1, 3 * hidden, device=device)
    weight = torch.empty(hidden, hidden, device=device)
    scan = mcgru_module._fused_scan(probe, weight, weight)
    return {cpu_scan.CompiledMCGRUScan: "compiled", fused_scan.FusedMCGRUScan: "triton"}.get(scan, "loop")


def _network(name: str, sizes: dict, device: torch.device) -> nn.Module:
    """`mcgru_loop` is MCGRU whose forward runs with `SCAN = "loop"`."""
    network = build_model("gru" if name == "gru" else "mcgru", hidden_size=sizes["hidden"],
                          num_layers=sizes["layers"]).to(device)
    if name == "mcgru_loop":
        network.forward = _with_loop(network.forward)
    return network


def _with_loop(forward: Callable) -> Callable:
    from mcgru.models import mcgru as mcgru_module

    def loop_forward(*args):
        previous, mcgru_module.SCAN = mcgru_module.SCAN, "loop"
        try:
            return forward(*args)
        finally:
            mcgru_module.SCAN = previous

    return loop_forward


def _timed_model(name: str, sizes: dict, device: torch.device, dtype) -> tuple[float, float]:
    """Median seconds of one Adam training step and of one inference forward, under autocast
    with `dtype` (None: float32)."""
    generator = torch.Generator().manual_seed(0)
    shape = (sizes["batch"], sizes["steps"], 1)
    ground_motion = torch.rand(shape, generator=generator).mul(2).sub(1).to(device)
    structure = torch.rand(sizes["batch"], 2, generator=generator).mul(2).sub(1).to(device)
    target = torch.rand(shape, generator=generator).mul(2).sub(1).to(device)
    network = _network(name, sizes, device).train()
    optimizer = torch.optim.Adam(network.parameters(), lr=1e-3)
    autocast = dict(device_type=device.type, dtype=dtype or torch.bfloat16, enabled=dtype is not None)

    def train():
        optimizer.zero_grad(set_to_none=True)
        with torch.autocast(**autocast):
            loss = nn.functional.mse_loss(network(ground_motion, structure).float(), target)
        loss.backward()
        optimizer.step()

    def infer():
        with torch.inference_mode(), torch.autocast(**autocast):
            network(ground_motion, structure)

    seconds = _median_seconds({"train": train, "infer": infer}, sizes["repeats"], sizes["warmup"],
                              device)
    return seconds["train"], seconds["infer"]


def _surrogate_batch_seconds(sizes: dict, device: torch.device, dtype) -> float:
    """Median seconds of MC-GRU inference on `surrogate_batch` responses of T steps."""
    network = build_model("mcgru", hidden_size=sizes["hidden"], num_layers=sizes["layers"])
    network.to(device).eval()
    batch = sizes["surrogate_batch"]
    ground_motion = torch.zeros(batch, sizes["steps"], 1, device=device).uniform_(-1, 1)
    structure = torch.zeros(batch, 2, device=device).uniform_(-1, 1)
    autocast = dict(device_type=device.type, dtype=dtype or torch.bfloat16, enabled=dtype is not None)

    def infer():
        with torch.inference_mode(), torch.autocast(**autocast):
            network(ground_motion, structure)

    return _median_seconds({"infer": infer}, sizes["repeats"], sizes["warmup"], device)["infer"]


def format_gpu_table(gpu: dict) -> str:
    """The GPU rows as a text table (seconds; ratios; surrogate throughput)."""
    s = gpu["sizes"]
    lines = [f"GPU rows ({gpu['device_name']}): B = {s['batch']}, T = {s['steps']}, hidden "
             f"{s['hidden']}, {s['layers']} layers, median of {s['repeats']}; mcgru = the "
             f"{gpu['mcgru_scan']} scan, mcgru_loop = the torch loop, gru = nn.GRU (cuDNN)",
             f"  {'precision':<10}  {'':5}  {'mcgru [s]':>10}  {'loop [s]':>10}  {'nn.GRU [s]':>10}"
             f"  {'mcgru/GRU':>9}  {'loop/mcgru':>10}"]

    def cell(row, key, width, spec):
        value = row.get(key)
        return f"{value:>{width}{spec}}" if isinstance(value, float) else f"{'error':>{width}}"

    for row in gpu["rows"]:
        for key, label in (("train", "train"), ("infer", "infer")):
            lines.append(f"  {row['precision']:<10}  {label:5}  {cell(row, f'mcgru_{key}_s', 10, '.4f')}"
                         f"  {cell(row, f'mcgru_loop_{key}_s', 10, '.4f')}"
                         f"  {cell(row, f'gru_{key}_s', 10, '.4f')}"
                         f"  {cell(row, f'mcgru_over_gru_{key}', 9, '.2f')}"
                         f"  {cell(row, f'loop_over_mcgru_{key}', 10, '.1f')}")
    column = gpu["column_s_per_analysis"]
    lines += ["", f"surrogate throughput, batch {s['surrogate_batch']}, against the OpenSees column "
              f"({'%.3f s per analysis' % column if column else 'unavailable'})"]
    for row in gpu["rows"]:
        rate = row.get("surrogate_responses_per_s")
        speedup = row.get("speedup_vs_column")
        lines.append(f"  {row['precision']:<10}  "
                     + (f"{rate:>10.4g} responses/s" if rate else f"{'error':>10}")
                     + (f"  speed-up {speedup:>9.4g}x" if speedup else ""))
    errors = [f"  {row['precision']} {k}: {v}" for row in gpu["rows"] for k, v in row.items()
              if k.endswith("_error")]
    return "\n".join(lines + (["", "errors:", *errors] if errors else []))
