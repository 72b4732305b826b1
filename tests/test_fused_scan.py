"""The fused Triton scan against the torch scan (the reference), on CPU tensors in Triton's interpreter.

`TRITON_INTERPRET=1` must be set before triton is first imported (triton.language's own @jit
helpers are decorated then): tests/conftest.py sets it for the session, this module again for a
run of it alone. Where triton is not importable, or was imported before the variable was set,
the interpreter tests skip with the reason; the fallback tests run everywhere.

Tolerance, float32: rtol = 1e-5 (the issue's bound) and atol = 1e-6 × max|reference| of each
tensor. An entry that cancels to near zero still carries the float32 rounding (~1e-7 relative)
of the larger terms summed into it (a weight gradient sums T·B products), so a purely relative
bound is meaningless there; 1e-6 of the tensor's scale is 10x below the rtol and 4x above the
largest error the rtol leaves over in these cases (2.3e-7 of the scale, measured here).
"""

from __future__ import annotations

import os

os.environ["TRITON_INTERPRET"] = "1"  # before mcgru's Triton kernels are first imported

import subprocess  # noqa: E402
import sys  # noqa: E402
import textwrap  # noqa: E402
import warnings  # noqa: E402

import pytest  # noqa: E402
import torch  # noqa: E402

from mcgru.models import MCGRU, fused_scan  # noqa: E402
from mcgru.models import mcgru as mcgru_module  # noqa: E402
from mcgru.models.fused_scan import FusedMCGRUScan  # noqa: E402
from mcgru.models.mcgru import _MCGRUScan  # noqa: E402


def _why_not_interpreted() -> str:
    """"" where the fused kernels run in Triton's interpreter here (a one-step smoke run), else
    why not."""
    if not fused_scan.available():
        return fused_scan.unavailable_reason()
    try:
        FusedMCGRUScan.apply(torch.zeros(1, 1, 3), torch.zeros(2, 1), torch.zeros(1, 1), False)
    except Exception as err:  # noqa: BLE001 — any failure here means "not testable this way"
        return (f"the kernels do not run in Triton's interpreter ({type(err).__name__}: {err}); "
                "was triton imported before TRITON_INTERPRET=1 was set?")
    return ""


WHY_NOT = _why_not_interpreted()
interpreted = pytest.mark.skipif(bool(WHY_NOT), reason=f"fused scan not testable: {WHY_NOT}")


def assert_close(actual: torch.Tensor, expected: torch.Tensor, name: str) -> None:
    """rtol 1e-5, atol 1e-6 of the reference's scale (see the module docstring)."""
    assert actual.dtype == expected.dtype and actual.shape == expected.shape, name
    atol = 1e-6 * max(expected.abs().max().item(), 1e-30)
    torch.testing.assert_close(actual, expected, rtol=1e-5, atol=atol, msg=lambda m: f"{name}: {m}")


def scan_inputs(steps: int, batch: int, hidden: int, seed: int = 0, dtype=torch.float32):
    """gates_x [T,B,3H] ~ N(0, 1), w_hrz [2H,H], w_hh [H,H] ~ N(0, 1/H), ∂L/∂states ~ N(0, 1)."""
    generator = torch.Generator().manual_seed(seed)
    gates_x = torch.randn(steps, batch, 3 * hidden, generator=generator).to(dtype)
    w_hrz = torch.randn(2 * hidden, hidden, generator=generator) / hidden ** 0.5
    w_hh = torch.randn(hidden, hidden, generator=generator) / hidden ** 0.5
    grad_states = torch.randn(steps, batch, hidden, generator=generator).to(dtype)
    return [t.requires_grad_() for t in (gates_x, w_hrz, w_hh)], grad_states


def run_scan(scan, inputs, grad_states, keep=True):
    """states and ∂L/∂(gates_x, w_hrz, w_hh) for the loss Σ grad_states ⊙ states."""
    states = scan.apply(*inputs, keep)
    return (states, *torch.autograd.grad(states, inputs, grad_states))


@interpreted
@pytest.mark.parametrize("steps, batch, hidden", [
    (1, 1, 1),  # one step, one row, the smallest hidden size (padded to 16)
    (7, 3, 5),
    (1, 16, 16),  # exactly one full tile
    (12, 17, 20),  # two tiles, the second with one row; hidden not a power of two
    (5, 33, 48),  # three tiles; hidden padded 48 -> 64
    (3, 2, 100),  # padded to 128
    (3, 2, fused_scan.MAX_HIDDEN),
    (300, 2, 3),  # a few hundred steps
])
def test_fused_scan_equals_torch_scan_outputs_and_gradients(steps, batch, hidden):
    inputs, grad_states = scan_inputs(steps, batch, hidden)
    fused = run_scan(FusedMCGRUScan, inputs, grad_states)
    reference = run_scan(_MCGRUScan, inputs, grad_states)
    for name, a, b in zip(("states", "grad gates_x", "grad w_hrz", "grad w_hh"), fused, reference):
        assert_close(a, b, name)
    # inference (nothing kept for a backward) gives the very same states
    without = FusedMCGRUScan.apply(*(t.detach() for t in inputs), False)
    torch.testing.assert_close(without, fused[0].detach(), rtol=0, atol=0)


@interpreted
def test_fused_scan_takes_bfloat16_gates_and_computes_in_float32():
    """Autocast gives bf16 gates_x: states come back in bf16, gradients in each input's dtype,
    and the arithmetic is float32 (the float32 weight gradients match the float32 reference
    run on the same bf16-rounded inputs to float32 accuracy)."""
    inputs, grad_states = scan_inputs(9, 5, 12, dtype=torch.bfloat16)
    states, grad_gates, grad_w_hrz, grad_w_hh = run_scan(FusedMCGRUScan, inputs, grad_states)
    assert states.dtype == grad_gates.dtype == torch.bfloat16
    assert grad_w_hrz.dtype == grad_w_hh.dtype == torch.float32
    gates32 = inputs[0].detach().float().requires_grad_()
    reference = run_scan(_MCGRUScan, [gates32, *inputs[1:]], grad_states.float())
    torch.testing.assert_close(states.float(), reference[0], rtol=0, atol=4e-3)  # bf16 rounding
    torch.testing.assert_close(grad_gates.float(), reference[1], rtol=8e-3, atol=1e-3)
    assert_close(grad_w_hrz, reference[2], "grad w_hrz")
    assert_close(grad_w_hh, reference[3], "grad w_hh")


@pytest.fixture
def fused_on_cpu(monkeypatch):
    """MCGRULayer takes the fused path on CPU tensors (as it does on CUDA ones)."""
    monkeypatch.setattr(mcgru_module, "SCAN", "triton")


@interpreted
@pytest.mark.parametrize("num_layers, hidden", [(1, 6), (2, 10), (3, 17)])
def test_mcgru_through_the_fused_scan_equals_the_cpu_path(num_layers, hidden, monkeypatch):
    """The whole network, every parameter's gradient included (the structural channel's
    W_sh, W_mh, b_s reach the loss through gates_x only, like any other parameter)."""
    torch.manual_seed(num_layers)
    net = MCGRU(hidden_size=hidden, num_layers=num_layers, input_size=2, output_size=3)
    ground_motion = torch.randn(5, 10, 2, requires_grad=True)
    structure = torch.randn(5, 2, requires_grad=True)
    wrt = [ground_motion, structure, *net.parameters()]
    names = ["ground_motion", "structure", *(n for n, _ in net.named_parameters())]

    def outputs_and_gradients():
        out = net(ground_motion, structure)
        return [out, *torch.autograd.grad((out * weights).sum(), wrt)]

    weights = torch.randn(5, 10, 3)
    reference = outputs_and_gradients()
    monkeypatch.setattr(mcgru_module, "SCAN", "triton")
    calls = []
    monkeypatch.setattr(FusedMCGRUScan, "apply",
                        lambda *a, _apply=FusedMCGRUScan.apply: calls.append(1) or _apply(*a))
    fused = outputs_and_gradients()
    assert len(calls) == num_layers  # every layer took the fused path
    for name, a, b in zip(["output", *names], fused, reference):
        assert b.abs().max() > 0, name
        assert_close(a, b, name)


@interpreted
def test_mcgru_trains_under_bf16_autocast_through_the_fused_scan(fused_on_cpu):
    """`--precision bf16-mixed`: bf16 gates_x into the fused scan, float32 parameter gradients."""
    torch.manual_seed(5)
    net = MCGRU(hidden_size=8, num_layers=2)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = net(torch.randn(3, 6, 1), torch.randn(3, 2))
    assert out.dtype == torch.bfloat16
    out.float().square().mean().backward()
    for name, parameter in net.named_parameters():
        assert parameter.grad is not None and parameter.grad.dtype == torch.float32, name
        assert torch.isfinite(parameter.grad).all() and parameter.grad.abs().max() > 0, name


def test_cpu_tensors_take_the_triton_scan_only_when_asked(monkeypatch):
    gates_x, w = torch.zeros(2, 1, 3 * 4), torch.zeros(4, 4)
    assert mcgru_module._fused_scan(gates_x, w, w) is not FusedMCGRUScan  # what users get on a CPU
    monkeypatch.setattr(mcgru_module, "SCAN", "triton")
    expected = FusedMCGRUScan if fused_scan.available() else None
    assert mcgru_module._fused_scan(gates_x, w, w) is expected
    # outside the kernel's limits: the loop
    big = torch.zeros(2, 1, 3 * (fused_scan.MAX_HIDDEN + 1))
    assert mcgru_module._fused_scan(big, w, w) is None
    assert mcgru_module._fused_scan(gates_x.double(), w.double(), w.double()) is None
    monkeypatch.setattr(mcgru_module, "SCAN", "loop")  # the loop everywhere
    assert mcgru_module._fused_scan(gates_x, w, w) is None


@interpreted
def test_a_kernel_that_cannot_compile_falls_back_to_the_loop(fused_on_cpu, monkeypatch):
    from triton.runtime.errors import OutOfResources

    class Refusing:
        def __getitem__(self, grid):
            def launch(*args, **kwargs):
                raise OutOfResources(300_000, 232_448, "shared memory")
            return launch

    kernels = type("Kernels", (), {"forward_kernel": Refusing(), "backward_kernel": Refusing()})
    monkeypatch.setattr(fused_scan, "_load", lambda: (kernels, ""))
    monkeypatch.setattr(fused_scan, "_refused", {})
    net = MCGRU(hidden_size=4, num_layers=1)
    x, s = torch.randn(2, 5, 1), torch.randn(2, 2)
    with pytest.warns(RuntimeWarning, match="OutOfResources.*torch loop"):
        out = net(x, s)
    monkeypatch.setattr(mcgru_module, "SCAN", "loop")
    torch.testing.assert_close(out, net(x, s), rtol=0, atol=0)
    assert not fused_scan.supports(torch.zeros(1, 1, 12), torch.zeros(4, 4))


def run_python(code: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONWARNINGS": "default", "OMP_NUM_THREADS": "1"}
    return subprocess.run([sys.executable, "-c", textwrap.dedent(code)], capture_output=True,
                          text=True, timeout=120, env=env)


def test_without_triton_mcgru_trains_on_the_torch_loop():
    """A process where `import triton` fails: no ImportError, a warning that names triton,
    and one Adam step on exactly the CPU path's numbers."""
    result = run_python("""
        import sys, warnings
        sys.modules["triton"] = None  # every `import triton` now raises ImportError
        import torch
        from mcgru.models import MCGRU, fused_scan
        from mcgru.models import mcgru as m
        assert not fused_scan.available() and "triton" in fused_scan.unavailable_reason()
        torch.manual_seed(0)
        net = MCGRU(hidden_size=8, num_layers=2)
        x, s = torch.randn(3, 7, 1), torch.randn(3, 2)
        m.SCAN = "loop"
        reference = net(x, s)
        m.SCAN = "triton"  # as a CUDA tensor would: ask for the Triton scan
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            out = net(x, s)
            net(x, s)
        assert [str(w.message) for w in caught if "triton" in str(w.message)], caught
        assert len(caught) == 1, [str(w.message) for w in caught]  # warned once
        assert torch.equal(out, reference)
        optimizer = torch.optim.Adam(net.parameters())
        out.square().mean().backward()
        optimizer.step()
        print("trained", "mcgru.models._triton_kernels" in sys.modules)
    """)
    assert result.returncode == 0, result.stderr
    assert result.stdout.split() == ["trained", "False"]


def test_a_cpu_forward_never_imports_the_kernels():
    result = run_python("""
        import sys, torch
        from mcgru.models import MCGRU
        MCGRU(hidden_size=4, num_layers=2)(torch.randn(2, 5, 1), torch.randn(2, 2)).sum().backward()
        print("mcgru.models._triton_kernels" in sys.modules)
    """)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "False"


def test_warnings_module_is_quiet_on_a_cpu(recwarn):
    """The CPU path emits no warning about triton, present or not."""
    warnings.simplefilter("always")
    MCGRU(hidden_size=4, num_layers=1)(torch.randn(1, 3, 1), torch.randn(1, 2))
    assert not [w for w in recwarn if "triton" in str(w.message)]
