"""The GPU check of the fused MC-GRU scan (issue 11), one run on a CUDA machine, < 5 min on an H100.

Run it through `scripts/gpu_check.sh` (or `make gpu-check`). Phases, each timed and reported:

1. correctness: `FusedMCGRUScan` on the GPU against `_MCGRUScan` on the CPU (the reference),
   states and all three gradients, float32 (rtol 1e-5, atol 1e-6 of each tensor's scale, as the
   interpreter tests; where that fails, it still passes if its error against a float64 CPU run
   is at most twice the float32 CPU scan's own error) and bf16 gates (float32 reference on the
   same rounded inputs, 3e-2 of the scale: bf16 output rounding and TF32 products); then MCGRU
   on CUDA, which must choose the fused scan by itself, against the same network on the CPU
   (outputs and every parameter's gradient, the structural channel's included).
2. bf16-mixed + DDP: the project's SurrogateModule under a Lightning Trainer with
   precision="bf16-mixed", strategy="ddp" (one device) for a few steps through the fused scan;
   and two processes (gloo) on the one GPU under DistributedDataParallel and bf16 autocast,
   whose reduced gradients (W_sh, W_mh, b_s included) must equal the mean of the two
   processes' own gradients.
3. launch-configuration sweep: fused forward + backward at B 64, T 1500, hidden 64, and
   inference at B 1024, for a few (BLOCK_B, NUM_WARPS); the shipped default is marked.
4. `python -m mcgru bench --out OUT/bench.json` and the issue's criteria read from it:
   MC-GRU training step <= 2x cuDNN nn.GRU (float32 row), surrogate speed-up over the OpenSees
   column per response >= 1000x at a batch of 1024.

Writes OUT/gpu_check.json (every number) and OUT/bench.json. Exit status: 0 all passed,
1 a correctness check failed, 2 only a speed criterion was missed, 3 no CUDA device.

`--dry-run` runs every phase on the CPU at tiny sizes, the kernels in Triton's interpreter and
the bench with --quick: it checks this script, not the GPU (tests/test_gpu_check.py, slow).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch

from mcgru.models import MCGRU, fused_scan
from mcgru.models import mcgru as mcgru_module
from mcgru.models.fused_scan import FusedMCGRUScan
from mcgru.models.mcgru import _MCGRUScan

SIZES = dict(
    float32_cases=[(1, 1, 1), (7, 3, 5), (64, 17, 20), (300, 33, 48), (200, 64, 64), (100, 20, 128),
                   (1500, 64, 64)],  # (T, B, H): odd sizes, ragged tiles, the bench size last
    bf16_cases=[(300, 33, 48), (1500, 64, 64)],
    model=dict(batch=16, steps=200, hidden=64), ddp=dict(batch=8, steps=300, hidden=32),
    lightning=dict(samples=32, steps=400, hidden=64),
    sweep=dict(batch=64, steps=1500, hidden=64, infer_batch=1024, repeats=5),
)
DRY_SIZES = dict(
    float32_cases=[(3, 2, 5), (12, 17, 20)], bf16_cases=[(10, 3, 12)],
    model=dict(batch=3, steps=8, hidden=6), ddp=dict(batch=2, steps=6, hidden=5),
    lightning=dict(samples=8, steps=6, hidden=5),
    sweep=dict(batch=3, steps=6, hidden=5, infer_batch=4, repeats=1),
)
"""Sizes of the GPU run, and of `--dry-run` (CPU, interpreter)."""
SWEEP = [(16, None, "ieee"), (16, 8, "ieee"), (32, None, "ieee"), (16, None, "tf32x3"),
         (16, 16, "tf32x3")]
"""(BLOCK_B, NUM_WARPS, FLOAT32_PRECISION) timed in phase 3; the first is the shipped default
(NUM_WARPS None: fused_scan.WARPS)."""


report: dict = {"checks": [], "failures": [], "speed_misses": []}


def log(message: str) -> None:
    print(message, flush=True)


def _shown(numbers: dict) -> str:
    return ", ".join(f"{k} {v:.3g}" if isinstance(v, float) else f"{k} {v}" for k, v in numbers.items())


def note(name: str, **numbers) -> None:
    """A measurement reported for a decision, not judged."""
    report["checks"].append({"name": name, "kind": "info", **numbers})
    log(f"  info  {name}  {_shown(numbers)}")


def check(name: str, ok: bool, **numbers) -> None:
    """A correctness check: recorded, printed, a failure counted."""
    report["checks"].append({"name": name, "ok": bool(ok), **numbers})
    if not ok:
        report["failures"].append(name)
    log(f"  {'PASS' if ok else 'FAIL'}  {name}  {_shown(numbers)}")


def speed_check(name: str, ok: bool, **numbers) -> None:
    """One of the issue's speed criteria: recorded, printed, a miss counted."""
    report["checks"].append({"name": name, "ok": bool(ok), "kind": "speed", **numbers})
    if not ok:
        report["speed_misses"].append(name)
    log(f"  {'PASS' if ok else 'MISS'}  {name}  {_shown(numbers)}")


class counting_fused_calls:
    """Context: counts `FusedMCGRUScan.apply` calls in `.calls`."""

    def __enter__(self):
        self.calls, self.apply = 0, FusedMCGRUScan.apply

        def counted(*args):
            self.calls += 1
            return self.apply(*args)

        FusedMCGRUScan.apply = counted
        return self

    def __exit__(self, *exc):
        FusedMCGRUScan.apply = self.apply


def synchronize(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def autocast(device: torch.device, enabled: bool = True):
    return torch.autocast(device.type, dtype=torch.bfloat16, enabled=enabled)


def scan_inputs(steps, batch, hidden, seed=0):
    """CPU tensors: gates_x [T,B,3H], w_hrz [2H,H], w_hh [H,H], ∂L/∂states [T,B,H]."""
    generator = torch.Generator().manual_seed(seed)
    gates_x = torch.randn(steps, batch, 3 * hidden, generator=generator)
    w_hrz = torch.randn(2 * hidden, hidden, generator=generator) / hidden ** 0.5
    w_hh = torch.randn(hidden, hidden, generator=generator) / hidden ** 0.5
    grad_states = torch.randn(steps, batch, hidden, generator=generator)
    return (gates_x, w_hrz, w_hh), grad_states


def run_scan(scan, inputs, grad_states, device, gates_dtype=None):
    """states and ∂L/∂(gates_x, w_hrz, w_hh) of `scan` on `device`, returned on the CPU."""
    leaves = [t.to(device).requires_grad_() for t in inputs]
    if gates_dtype is not None:  # gates in a half dtype, weights float32 (as MCGRULayer passes them)
        leaves[0] = inputs[0].to(device, gates_dtype).requires_grad_()
    states = scan.apply(*leaves, True)
    grads = torch.autograd.grad(states, leaves, grad_states.to(device, states.dtype))
    return [t.detach().cpu() for t in (states, *grads)]


def scaled_error(a: torch.Tensor, b: torch.Tensor) -> float:
    """max |a - b| / max |b|."""
    return ((a.double() - b.double()).abs().max() / b.double().abs().max().clamp_min(1e-30)).item()


def within(a: torch.Tensor, b: torch.Tensor, rtol=1e-5, scale_atol=1e-6) -> bool:
    """The interpreter tests' bound: |a - b| <= rtol |b| + scale_atol max |b| everywhere."""
    excess = (a.double() - b.double()).abs() - rtol * b.double().abs()
    return bool((excess <= scale_atol * b.double().abs().max()).all())


def phase_correctness(device, sizes) -> None:
    log("\n1. correctness: fused scan on the device against the CPU scan")
    names = ("states", "grad gates_x", "grad w_hrz", "grad w_hh")
    for steps, batch, hidden in sizes["float32_cases"]:
        inputs, grad_states = scan_inputs(steps, batch, hidden)
        fused = run_scan(FusedMCGRUScan, inputs, grad_states, device)
        cpu32 = run_scan(_MCGRUScan, inputs, grad_states, "cpu")
        cpu64 = run_scan(_MCGRUScan, [t.double() for t in inputs], grad_states.double(), "cpu")
        for name, f, c32, c64 in zip(names, fused, cpu32, cpu64):
            close = within(f, c32)
            fused_err, cpu_err = scaled_error(f, c64), scaled_error(c32, c64)
            check(f"float32 T={steps} B={batch} H={hidden} {name}",
                  close or fused_err <= 2 * cpu_err + 1e-7, vs_cpu32=scaled_error(f, c32),
                  fused_vs_f64=fused_err, cpu32_vs_f64=cpu_err, rtol_1e5=close)
    # the faster float32 option, reported only (FLOAT32_PRECISION = "tf32x3" if it is close)
    steps, batch, hidden = sizes["float32_cases"][-1]
    inputs, grad_states = scan_inputs(steps, batch, hidden)
    previous, fused_scan.FLOAT32_PRECISION = fused_scan.FLOAT32_PRECISION, "tf32x3"
    try:
        fused = run_scan(FusedMCGRUScan, inputs, grad_states, device)
    finally:
        fused_scan.FLOAT32_PRECISION = previous
    cpu32 = run_scan(_MCGRUScan, inputs, grad_states, "cpu")
    cpu64 = run_scan(_MCGRUScan, [t.double() for t in inputs], grad_states.double(), "cpu")
    for name, f, c32, c64 in zip(names, fused, cpu32, cpu64):
        note(f"tf32x3 float32 T={steps} B={batch} H={hidden} {name}", fused_vs_f64=scaled_error(f, c64),
             cpu32_vs_f64=scaled_error(c32, c64), rtol_1e5_vs_cpu32=within(f, c32))
    for steps, batch, hidden in sizes["bf16_cases"]:
        inputs, grad_states = scan_inputs(steps, batch, hidden)
        grad_states = grad_states.bfloat16().float()
        fused = run_scan(FusedMCGRUScan, inputs, grad_states, device, torch.bfloat16)
        reference = run_scan(_MCGRUScan, [inputs[0].bfloat16().float(), *inputs[1:]], grad_states, "cpu")
        for name, f, r in zip(names, fused, reference):
            err = scaled_error(f.float(), r)
            check(f"bf16 T={steps} B={batch} H={hidden} {name}", err <= 3e-2, vs_cpu32=err)

    m = sizes["model"]
    for precision in ("float32", "bf16-mixed"):
        torch.manual_seed(0)
        cpu_net = MCGRU(hidden_size=m["hidden"], num_layers=2)
        net = MCGRU(hidden_size=m["hidden"], num_layers=2).to(device)
        net.load_state_dict(cpu_net.state_dict())
        generator = torch.Generator().manual_seed(1)
        x = torch.rand(m["batch"], m["steps"], 1, generator=generator) * 2 - 1
        s = torch.rand(m["batch"], 2, generator=generator) * 2 - 1
        weights = torch.randn(m["batch"], m["steps"], 1, generator=generator)
        with counting_fused_calls() as counter, autocast(device, precision != "float32"):
            out = net(x.to(device), s.to(device))
        (out.float() * weights.to(device)).sum().backward()
        reference = cpu_net(x, s)
        (reference * weights).sum().backward()
        check(f"MCGRU on {device.type} chooses the fused scan ({precision})", counter.calls == 2,
              calls=counter.calls)
        tolerance = 1e-5 if precision == "float32" else 5e-2
        err = scaled_error(out.detach().float().cpu(), reference.detach())
        check(f"MCGRU {precision} output vs CPU", err <= tolerance, err=err)
        for (name, p), p_cpu in zip(net.named_parameters(), cpu_net.parameters()):
            err = scaled_error(p.grad.cpu(), p_cpu.grad)
            ok = p.grad.dtype == torch.float32 and (
                err <= tolerance or precision == "float32" and within(p.grad.cpu(), p_cpu.grad))
            check(f"MCGRU {precision} grad {name} vs CPU", ok, err=err)


def _ddp_batch(rank: int, ddp: dict):
    generator = torch.Generator().manual_seed(100 + rank)
    shape = (ddp["batch"], ddp["steps"], 1)
    return (torch.rand(shape, generator=generator) * 2 - 1,
            torch.rand(ddp["batch"], 2, generator=generator) * 2 - 1,
            torch.randn(shape, generator=generator))


def _ddp_gradients(rank: int, ddp: dict, device: torch.device, wrap=None) -> dict:
    """Parameter gradients of one bf16-autocast MSE step on rank's batch (`wrap`: DDP)."""
    torch.manual_seed(0)
    net = MCGRU(hidden_size=ddp["hidden"], num_layers=2).to(device)
    model = wrap(net) if wrap else net
    x, s, y = _ddp_batch(rank, ddp)
    with autocast(device):
        prediction = model(x.to(device), s.to(device))
    torch.nn.functional.mse_loss(prediction.float(), y.to(device)).backward()
    return {n: p.grad.cpu() for n, p in net.named_parameters()}


def _ddp_worker(rank: int, world: int, port: int, folder: str, ddp: dict, device_type: str,
                scan: str) -> None:
    import torch.distributed as dist
    from torch.nn.parallel import DistributedDataParallel

    mcgru_module.SCAN = scan
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    dist.init_process_group("gloo", rank=rank, world_size=world)  # two ranks may share one GPU
    device = torch.device(device_type)
    ids = [0] if device.type == "cuda" else None
    grads = _ddp_gradients(rank, ddp, device, lambda net: DistributedDataParallel(net, device_ids=ids))
    torch.save(grads, f"{folder}/rank{rank}.pt")
    dist.destroy_process_group()


def phase_ddp_and_mixed_precision(device, sizes) -> None:
    log("\n2. bf16-mixed and DDP through the fused scan")
    import lightning.pytorch as pl
    from torch.utils.data import DataLoader, Dataset

    from mcgru.data.cases import signature
    from mcgru.surrogate.module import SurrogateModule

    lit = sizes["lightning"]

    class Batches(Dataset):
        def __len__(self):
            return lit["samples"]

        def __getitem__(self, i):
            generator = torch.Generator().manual_seed(i)
            return {"ground_motion": torch.rand(lit["steps"], 1, generator=generator) * 2 - 1,
                    "structure": torch.rand(2, generator=generator) * 2 - 1,
                    "response": torch.rand(lit["steps"], 1, generator=generator) * 2 - 1,
                    "mask": torch.ones(lit["steps"], 1, dtype=torch.bool)}

    torch.manual_seed(0)
    module = SurrogateModule({"name": "mcgru", "hidden_size": lit["hidden"], "num_layers": 2},
                             sign_flip=True, signature=signature("linear"))  # unit scalers
    before = {n: p.detach().clone() for n, p in module.named_parameters()}
    batches = 4
    trainer = pl.Trainer(accelerator="gpu" if device.type == "cuda" else "cpu", devices=1,
                         strategy="ddp", precision="bf16-mixed", max_steps=batches, logger=False,
                         enable_checkpointing=False, enable_progress_bar=False,
                         enable_model_summary=False, limit_val_batches=0)
    with counting_fused_calls() as counter:
        trainer.fit(module, DataLoader(Batches(), batch_size=lit["samples"] // batches))
    moved = all(not torch.equal(before[n].cpu(), p.detach().cpu()) for n, p in module.named_parameters())
    loss = float(trainer.callback_metrics.get("train/loss", float("nan")))
    check("Lightning precision=bf16-mixed strategy=ddp fits through the fused scan",
          counter.calls >= 2 * batches and moved and loss == loss, fused_calls=counter.calls,
          all_parameters_moved=moved, loss=loss)

    import torch.multiprocessing as mp

    ddp = sizes["ddp"]
    with tempfile.TemporaryDirectory() as folder:
        port = 29500 + os.getpid() % 1000
        mp.spawn(_ddp_worker, args=(2, port, folder, ddp, device.type, mcgru_module.SCAN),
                 nprocs=2, join=True)
        reduced = [torch.load(f"{folder}/rank{r}.pt") for r in range(2)]
    own = [_ddp_gradients(rank, ddp, device) for rank in range(2)]
    for name in own[0]:
        mean = (own[0][name] + own[1][name]) / 2
        err = max(scaled_error(reduced[r][name], mean) for r in range(2))
        check(f"DDP (2 processes, bf16 autocast) reduced grad {name} = mean of both", err <= 1e-3,
              err=err)


def _time(fn, device, repeats=5, warmup=2) -> float:
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        synchronize(device)
        start = time.perf_counter()
        fn()
        synchronize(device)
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def phase_sweep(device, sizes) -> None:
    w = sizes["sweep"]
    hidden, steps, repeats = w["hidden"], w["steps"], w["repeats"]
    log(f"\n3. launch configurations of the fused kernels, float32, one layer, T {steps}, "
        f"hidden {hidden}, median of {repeats}")
    gates = torch.randn(steps, w["batch"], 3 * hidden, device=device, requires_grad=True)
    gates_infer = torch.randn(steps, w["infer_batch"], 3 * hidden, device=device)
    w_hrz = (torch.randn(2 * hidden, hidden, device=device) / hidden ** 0.5).requires_grad_()
    w_hh = (torch.randn(hidden, hidden, device=device) / hidden ** 0.5).requires_grad_()
    grad = torch.randn(steps, w["batch"], hidden, device=device)
    rnn = torch.nn.GRU(1, hidden, 1).to(device)  # one cuDNN layer, for scale
    x = torch.randn(steps, w["batch"], 1, device=device)

    def cudnn_layer():
        out, _ = rnn(x)
        out.backward(grad)

    cudnn = _time(cudnn_layer, device, repeats)
    log(f"  one nn.GRU layer (cuDNN on CUDA), B {w['batch']}, forward + backward: {cudnn * 1e3:.2f} ms")
    rows = []
    default = (fused_scan.BLOCK_B, fused_scan.NUM_WARPS, fused_scan.FLOAT32_PRECISION)
    try:
        for block_b, warps, precision in SWEEP:
            fused_scan.BLOCK_B, fused_scan.NUM_WARPS = block_b, warps
            fused_scan.FLOAT32_PRECISION = precision
            warps = fused_scan.launch_options(torch.float32, hidden)["num_warps"]

            def train():
                states = FusedMCGRUScan.apply(gates, w_hrz, w_hh, True)
                torch.autograd.grad(states, (gates, w_hrz, w_hh), grad)

            def infer():
                FusedMCGRUScan.apply(gates_infer, w_hrz.detach(), w_hh.detach(), False)

            row = {"block_b": block_b, "num_warps": warps, "precision": precision}
            try:
                row.update(train_ms=_time(train, device, repeats) * 1e3,
                           infer_ms=_time(infer, device, repeats) * 1e3)
                shown = (f"fwd+bwd B {w['batch']} {row['train_ms']:.2f} ms "
                         f"({row['train_ms'] / 1e3 / cudnn:.2f}x nn.GRU), "
                         f"inference B {w['infer_batch']} {row['infer_ms']:.2f} ms")
            except Exception as err:  # noqa: BLE001 — a configuration that fails is a result
                row["error"] = shown = f"{type(err).__name__}: {err}".splitlines()[0]
            rows.append(row)
            default_mark = "  (default)" if len(rows) == 1 else ""
            log(f"  BLOCK_B {block_b:>3}  warps {warps:>2}  {precision:<6}  {shown}{default_mark}")
    finally:
        fused_scan.BLOCK_B, fused_scan.NUM_WARPS, fused_scan.FLOAT32_PRECISION = default
    report["sweep"] = {"cudnn_layer_ms": cudnn * 1e3, "rows": rows}


def phase_bench(device, sizes, out: Path, dry_run: bool) -> None:
    log("\n4. mcgru bench")
    bench_json = out / "bench.json"
    command = [sys.executable, "-m", "mcgru", "bench", "--out", str(bench_json)]
    if dry_run:
        command += ["--quick", "--device", "cpu"]
    result = subprocess.run(command)
    if result.returncode != 0 or not bench_json.exists():
        check("mcgru bench ran", False, returncode=result.returncode)
        return
    results = json.loads(bench_json.read_text())
    if dry_run:  # a CPU bench has no GPU rows: make them here, at quick sizes
        from mcgru import bench

        results["gpu"] = bench.gpu_benchmarks(bench.GPU_QUICK, device, results["inference"])
    gpu = results.get("gpu")
    if gpu is None:
        check("bench.json has the GPU rows", False)
        return
    report["bench_gpu"] = gpu
    log(f"\ncriteria (device {gpu['device_name']}, mcgru = the {gpu['mcgru_scan']} scan):")
    for row in gpu["rows"]:
        ratio = row.get("mcgru_over_gru_train")
        numbers = dict(ratio=ratio, loop_over_fused=row.get("loop_over_mcgru_train"))
        name = f"training step mcgru/nn.GRU <= 2 ({row['precision']})"
        if row["precision"] == "float32":
            speed_check(name, ratio is not None and ratio <= 2, **numbers)
        else:
            log(f"  {'(ok)' if ratio is not None and ratio <= 2 else '(over)'}  {name}  "
                f"{_shown(numbers)}  [reported, not a criterion]")
    speedup = gpu["rows"][0].get("speedup_vs_column")
    speed_check(f"surrogate speed-up over the column >= 1000x at batch {gpu['sizes']['surrogate_batch']}",
                speedup is not None and speedup >= 1000, speedup=speedup)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="gpu-check", help="folder of gpu_check.json and bench.json")
    parser.add_argument("--skip", nargs="*", default=[], choices=("correctness", "ddp", "sweep", "bench"),
                        help="phases to leave out (e.g. on a rerun)")
    parser.add_argument("--dry-run", action="store_true",
                        help="CPU, tiny sizes, kernels in Triton's interpreter: tests this script")
    args = parser.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if args.dry_run:
        os.environ["TRITON_INTERPRET"] = "1"  # before the kernels are first imported
        mcgru_module.SCAN = "triton"
        device, sizes = torch.device("cpu"), DRY_SIZES
    elif torch.cuda.is_available():
        device, sizes = torch.device("cuda"), SIZES
    else:
        log("no CUDA device: nothing to check here (the interpreter tests cover the kernels on a CPU)")
        return 3
    if not fused_scan.available():
        log(f"fused scan unavailable: {fused_scan.unavailable_reason()}")
        return 1
    import triton

    report["environment"] = {
        "device": torch.cuda.get_device_name(device) if device.type == "cuda" else "cpu (dry run)",
        "capability": list(torch.cuda.get_device_capability(device)) if device.type == "cuda" else None,
        "torch": torch.__version__, "triton": triton.__version__, "python": sys.version.split()[0]}
    log(f"environment: {report['environment']}")
    phases = {"correctness": phase_correctness, "ddp": phase_ddp_and_mixed_precision,
              "sweep": phase_sweep,
              "bench": lambda device, sizes: phase_bench(device, sizes, out, args.dry_run)}
    report["seconds"] = {}
    for name, phase in phases.items():
        if name in args.skip:
            continue
        start = time.perf_counter()
        try:
            phase(device, sizes)
        except Exception as err:  # noqa: BLE001 — report it and go on to the next phase
            import traceback

            traceback.print_exc()
            check(f"phase {name} ran", False, error=f"{type(err).__name__}: {err}")
        report["seconds"][name] = time.perf_counter() - start
        log(f"  ({name}: {report['seconds'][name]:.0f} s)")
        (out / "gpu_check.json").write_text(json.dumps(report, indent=2, default=str) + "\n")
    log(f"\ncorrectness failures: {report['failures'] or 'none'}; "
        f"speed criteria missed: {report['speed_misses'] or 'none'}")
    return 1 if report["failures"] else 2 if report["speed_misses"] else 0


if __name__ == "__main__":
    sys.exit(main())
