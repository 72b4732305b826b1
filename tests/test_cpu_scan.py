"""The compiled CPU scan (`mcgru.models.cpu_scan`) against the torch scan `_MCGRUScan` (the reference).

float32: rtol 1e-5 and atol 1e-6 of each tensor's scale, as for the Triton scan (the reason is in
tests/test_fused_scan.py's docstring); float64: `torch.autograd.gradcheck`.
"""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
import torch

from mcgru.models import MCGRU, cpu_scan
from mcgru.models import mcgru as mcgru_module
from mcgru.models.cpu_scan import CompiledMCGRUScan
from mcgru.models.mcgru import _MCGRUScan

compiled = pytest.mark.skipif(not cpu_scan.available(), reason=f"no compiled scan: {cpu_scan.unavailable_reason()}")


def assert_close(actual: torch.Tensor, expected: torch.Tensor, name: str) -> None:
    assert actual.dtype == expected.dtype and actual.shape == expected.shape, name
    atol = 1e-6 * max(expected.abs().max().item(), 1e-30)
    torch.testing.assert_close(actual, expected, rtol=1e-5, atol=atol, msg=lambda m: f"{name}: {m}")


def scan_inputs(steps: int, batch: int, hidden: int, seed: int = 0, dtype=torch.float32):
    """projection [T,B,3H] ~ N(0, 1), bias [B,3H] ~ N(0, 1/4), w_hrz [2H,H], w_hh [H,H] ~ N(0, 1/H),
    ∂L/∂states ~ N(0, 1)."""
    generator = torch.Generator().manual_seed(seed)
    projection = torch.randn(steps, batch, 3 * hidden, generator=generator, dtype=dtype)
    bias = torch.randn(batch, 3 * hidden, generator=generator, dtype=dtype) / 2
    w_hrz = torch.randn(2 * hidden, hidden, generator=generator, dtype=dtype) / hidden ** 0.5
    w_hh = torch.randn(hidden, hidden, generator=generator, dtype=dtype) / hidden ** 0.5
    grad_states = torch.randn(steps, batch, hidden, generator=generator, dtype=dtype)
    return [t.requires_grad_() for t in (projection, bias, w_hrz, w_hh)], grad_states


def run_compiled(inputs, grad_states, keep=True):
    """states and ∂L/∂(projection, bias, w_hrz, w_hh) for the loss Σ grad_states ⊙ states."""
    states = CompiledMCGRUScan.apply(*inputs, keep)
    return (states, *torch.autograd.grad(states, inputs, grad_states))


def run_reference(inputs, grad_states):
    """The same through `_MCGRUScan` of gates_x = projection + bias."""
    projection, bias, w_hrz, w_hh = inputs
    states = _MCGRUScan.apply(projection + bias, w_hrz, w_hh, True)
    return (states, *torch.autograd.grad(states, inputs, grad_states))


NAMES = ("states", "grad projection", "grad bias", "grad w_hrz", "grad w_hh")


@compiled
@pytest.mark.parametrize("steps, batch, hidden", [
    (1, 1, 1),  # T = 1, batch 1, hidden 1 (padded to one vector)
    (7, 3, 5),  # odd batch, hidden not a power of two
    (12, 17, 20),  # 4 row blocks and one row
    (5, 33, 48),
    (3, 2, 100),
    (40, 6, 130),  # more than one register block of columns, and a tail vector
    (300, 2, 3),  # a few hundred steps
    (500, 9, 64),  # the paper's hidden size, an odd batch
])
def test_compiled_scan_equals_torch_scan_outputs_and_gradients(steps, batch, hidden):
    inputs, grad_states = scan_inputs(steps, batch, hidden)
    fused = run_compiled(inputs, grad_states)
    reference = run_reference(inputs, grad_states)
    for name, a, b in zip(NAMES, fused, reference):
        assert_close(a, b, name)
    # inference (nothing kept for a backward) gives the very same states
    without = CompiledMCGRUScan.apply(*(t.detach() for t in inputs), False)
    torch.testing.assert_close(without, fused[0].detach(), rtol=0, atol=0)


@compiled
@pytest.mark.parametrize("steps, batch, hidden", [(1, 1, 1), (6, 3, 5), (4, 5, 9)])
def test_compiled_scan_passes_gradcheck_in_float64(steps, batch, hidden):
    inputs, _ = scan_inputs(steps, batch, hidden, seed=steps, dtype=torch.float64)
    assert torch.autograd.gradcheck(lambda *a: CompiledMCGRUScan.apply(*a, True), inputs)
    # and the float64 numbers are the reference's to float64 rounding
    for name, a, b in zip(NAMES, run_compiled(inputs, inputs[0][..., :hidden]),
                          run_reference(inputs, inputs[0][..., :hidden])):
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12, msg=lambda m: f"{name}: {m}")


@compiled
def test_the_batch_split_over_threads_gives_the_same_numbers():
    """Rows are independent through the loop: 1, 2 and 3 threads agree to the last bit (the
    states and the gradients the kernel computes; the weight gradients are torch's products)."""
    inputs, grad_states = scan_inputs(50, 11, 24)
    previous = torch.get_num_threads()
    try:
        results = []
        for threads in (1, 2, 3):
            torch.set_num_threads(threads)
            results.append(run_compiled(inputs, grad_states)[:3])  # what the kernel computes
    finally:
        torch.set_num_threads(previous)
    for other in results[1:]:
        for a, b in zip(results[0], other):
            torch.testing.assert_close(a, b, rtol=0, atol=0)


@compiled
@pytest.mark.parametrize("num_layers, hidden", [(1, 6), (2, 10), (3, 17)])
def test_mcgru_through_the_compiled_scan_equals_the_torch_loop(num_layers, hidden, monkeypatch):
    """The whole network on CPU tensors, every parameter's gradient included, against SCAN = "loop"."""
    torch.manual_seed(num_layers)
    net = MCGRU(hidden_size=hidden, num_layers=num_layers, input_size=2, output_size=3)
    ground_motion = torch.randn(5, 10, 2, requires_grad=True)
    structure = torch.randn(5, 2, requires_grad=True)
    wrt = [ground_motion, structure, *net.parameters()]
    names = ["ground_motion", "structure", *(n for n, _ in net.named_parameters())]
    weights = torch.randn(5, 10, 3)

    def outputs_and_gradients():
        out = net(ground_motion, structure)
        return [out, *torch.autograd.grad((out * weights).sum(), wrt)]

    monkeypatch.setattr(mcgru_module, "SCAN", "loop")
    reference = outputs_and_gradients()
    monkeypatch.setattr(mcgru_module, "SCAN", "auto")
    calls = []
    monkeypatch.setattr(CompiledMCGRUScan, "apply",
                        lambda *a, _apply=CompiledMCGRUScan.apply: calls.append(1) or _apply(*a))
    fused = outputs_and_gradients()
    assert len(calls) == num_layers  # every layer took the compiled path
    for name, a, b in zip(["output", *names], fused, reference):
        assert b.abs().max() > 0, name
        assert_close(a, b, name)


def test_cpu_tensors_choose_the_compiled_scan_where_it_applies(monkeypatch):
    gates_x, w = torch.zeros(2, 1, 3 * 4), torch.zeros(4, 4)
    expected = CompiledMCGRUScan if cpu_scan.available() else None
    assert mcgru_module._fused_scan(gates_x, w, w) is expected
    assert mcgru_module._fused_scan(gates_x.double(), w.double(), w.double()) is expected
    assert mcgru_module._fused_scan(gates_x.bfloat16(), w, w) is None  # autocast: the loop
    assert mcgru_module._fused_scan(gates_x, w.double(), w) is None  # mixed dtypes: the loop
    monkeypatch.setattr(mcgru_module, "SCAN", "loop")
    assert mcgru_module._fused_scan(gates_x, w, w) is None
    monkeypatch.setattr(mcgru_module, "SCAN", "fast")
    with pytest.raises(ValueError, match="'fast'.*valid: auto, loop, triton"):
        mcgru_module._fused_scan(gates_x, w, w)


def test_without_a_compiler_mcgru_warns_once_and_trains_on_the_torch_loop(tmp_path):
    """A process whose C++ compiler does not exist (and a fresh extension cache): the build
    fails, one warning says why, and the numbers are the torch loop's."""
    code = """
        import warnings, torch
        from mcgru.models import MCGRU, cpu_scan
        from mcgru.models import mcgru as m
        torch.manual_seed(0)
        net = MCGRU(hidden_size=8, num_layers=2)
        x, s = torch.randn(3, 7, 1), torch.randn(3, 2)
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            out = net(x, s)
            net(x, s).square().mean().backward()
        messages = [str(w.message) for w in caught if issubclass(w.category, RuntimeWarning)]
        assert len(messages) == 1, messages
        assert "torch time loop" in messages[0] and "could not be built" in messages[0], messages
        assert not cpu_scan.available()
        m.SCAN = "loop"
        assert torch.equal(out, net(x, s))
        print("fell back")
    """
    env = {**os.environ, "CXX": str(tmp_path / "no-such-compiler"), "OMP_NUM_THREADS": "1",
           "TORCH_EXTENSIONS_DIR": str(tmp_path / "extensions")}
    result = subprocess.run([sys.executable, "-c", textwrap.dedent(code)], capture_output=True, text=True,
                            timeout=300, env=env)
    assert result.returncode == 0, result.stdout + result.stderr
    assert result.stdout.strip() == "fell back"


@compiled
def test_a_build_lock_left_by_a_killed_process_does_not_stop_the_next_one(tmp_path):
    """cpp_extension's lock file left in the build folder (a process SIGKILLed inside its load,
    as the killed-study test does) made every later process wait for it forever; now the next
    process takes mcgru's own lock, removes the stale file and loads the build."""
    env = {**os.environ, "OMP_NUM_THREADS": "1", "TORCH_EXTENSIONS_DIR": str(tmp_path / "extensions")}
    code = "from mcgru.models import cpu_scan; print(cpu_scan.available(), cpu_scan.build_folder())"
    first = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, env=env)
    assert first.stdout.split()[0] == "True", first.stdout + first.stderr
    stale = Path(first.stdout.split()[1]) / cpu_scan.TORCH_LOCK
    stale.write_text("")  # what a killed process leaves
    second = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, env=env)
    assert second.stdout.split()[0] == "True", second.stdout + second.stderr
    assert not stale.exists()
