"""The MC-GRU recurrence (paper eq. 2, 3, 5, 6) in compiled code, for CPU tensors.

`mcgru.models.mcgru._MCGRUScan` runs the time loop in torch: about 28 ATen calls per step for
two layers, forward and backward, each on a [B, H]-sized operand, so a training step at
T = 1500 is dominated by dispatch and unfused elementwise passes, not arithmetic. This module
runs the whole loop, both directions, in `_cpu_scan.cpp`: per step and row block, the two
recurrent products in one register-blocked kernel ([4 rows, K] x [K, N], the weights padded to
whole SIMD vectors) and every gate's arithmetic fused over vectors, in float32 (float64 for
gradcheck). The rows of the batch are independent through the loop, so with n intra-op threads
(`torch.get_num_threads()`) the batch is split into n slices that run with no synchronisation.
The input projections and the weight gradients stay single large GEMMs in torch (MKL / oneDNN),
as in `_MCGRUScan`.

Build: the first use compiles `_cpu_scan.cpp` (plain C++17, no torch headers: a second or two)
with `torch.utils.cpp_extension.load` (ninja, the system's C++ compiler, `-O3 -march=native`)
into torch's extension cache (`$TORCH_EXTENSIONS_DIR`, default ~/.cache/torch_extensions), under
a name that holds a digest of the source, the flags and this CPU's model and instruction set,
so machines that share a home folder never load each other's build. Concurrent processes (DDP
ranks, test workers, tuning workers) build it once: each holds mcgru's own lock of the build
(`mcgru.platform.locking`: an flock, released by the OS when its holder dies) around
`cpp_extension.load`. cpp_extension's own lock file (a plain file that every load creates and
removes, also over a finished build) stays behind when a process is killed inside the load, and
every later process then waited for it forever; under mcgru's lock no other process holds it, so
one left there is removed first. It is called through ctypes
(which releases the GIL). Where it cannot be built or loaded (no compiler, no ninja, a sandbox),
`available()` is False, `unavailable_reason()` says why, and MC-GRU runs the torch loop with one
warning.
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import logging
import os
import platform
from pathlib import Path

import torch

from mcgru.platform import locking

SOURCE = Path(__file__).with_name("_cpu_scan.cpp")
CFLAGS = ("-O3", "-march=native", "-std=c++17")
TORCH_LOCK = "lock"
"""cpp_extension's lock file in the build folder (its `FileBaton`)."""
DTYPES = {torch.float32: "f32", torch.float64: "f64"}
"""Dtypes the compiled scan takes (gates_x and both weights alike), with their symbol suffix."""


def _cpu_signature() -> str:
    """This CPU's model and instruction-set flags (what `-march=native` compiles for)."""
    try:
        lines = Path("/proc/cpuinfo").read_text().splitlines()
    except OSError:
        lines = []
    keys = ("model name", "flags", "Features", "CPU part")
    wanted = [line for line in lines if line.split(":")[0].strip() in keys]
    return "\n".join([platform.machine(), platform.processor(), *dict.fromkeys(wanted)])


def build_name() -> str:
    """The extension's name: source, flags and CPU digested (a new build for any change)."""
    digest = hashlib.sha256(SOURCE.read_bytes())
    digest.update(" ".join(CFLAGS).encode())
    digest.update(_cpu_signature().encode())
    return f"mcgru_cpu_scan_{digest.hexdigest()[:16]}"


def build_folder() -> Path:
    """The build's folder: `build_name` in torch's extension cache (``$TORCH_EXTENSIONS_DIR``,
    else ~/.cache/torch_extensions)."""
    from torch.utils import cpp_extension

    return Path(os.environ.get("TORCH_EXTENSIONS_DIR") or cpp_extension.get_default_build_root()) / build_name()


def _put_ninja_on_path() -> None:
    """cpp_extension runs `ninja` from PATH: add the `ninja` package's own binary (a dependency
    of mcgru) for processes started without their virtual environment activated."""
    try:
        import ninja
    except ImportError:
        return  # a system ninja may still be on PATH
    folders = os.environ.get("PATH", "").split(os.pathsep)
    if ninja.BIN_DIR not in folders:
        os.environ["PATH"] = os.pathsep.join([ninja.BIN_DIR, *folders])


@functools.cache
def _load() -> tuple[ctypes.CDLL | None, str]:
    """(the compiled library, "") or (None, why it cannot be used); builds on the first call."""
    try:
        from torch.utils import cpp_extension

        _put_ninja_on_path()
        folder = build_folder()
        folder.mkdir(parents=True, exist_ok=True)
        with locking.exclusive(folder.with_name(folder.name + ".lock"), f"the build of {folder.name}",
                               level=logging.INFO):
            (folder / TORCH_LOCK).unlink(missing_ok=True)  # left by a process killed while loading
            path = cpp_extension.load(name=folder.name, sources=[str(SOURCE)], extra_cflags=list(CFLAGS),
                                      build_directory=str(folder), is_python_module=False, verbose=False)
        library = ctypes.CDLL(path)
    except Exception as err:  # noqa: BLE001 — any build or load failure means "use the loop"
        first = str(err).strip().splitlines()[:1] or [""]
        return None, f"the compiled CPU scan could not be built or loaded ({type(err).__name__}: {first[0]})"
    pointer, size, flag = ctypes.c_void_p, ctypes.c_int64, ctypes.c_int
    for suffix in DTYPES.values():
        forward = getattr(library, f"mcgru_scan_forward_{suffix}")
        forward.argtypes = [pointer] * 8 + [size] * 3 + [flag, flag]
        backward = getattr(library, f"mcgru_scan_backward_{suffix}")
        backward.argtypes = [pointer] * 8 + [size] * 3 + [flag]
        forward.restype = backward.restype = flag
    return library, ""


def available() -> bool:
    """Whether the compiled scan runs here (built on the first call)."""
    return _load()[0] is not None


def unavailable_reason() -> str:
    """Why the compiled scan cannot run here; "" where it can."""
    return _load()[1]


def supports(projection: torch.Tensor, *others: torch.Tensor) -> bool:
    """CPU tensors of one dtype in `DTYPES` (autocast's bfloat16 runs the torch loop), built."""
    return (projection.device.type == "cpu" and projection.dim() == 3 and projection.dtype in DTYPES
            and all(t.device.type == "cpu" and t.dtype == projection.dtype for t in others) and available())


def _address(tensor: torch.Tensor | None) -> int | None:
    return None if tensor is None else tensor.data_ptr()


def forward(projection: torch.Tensor, bias: torch.Tensor, w_hrz: torch.Tensor, w_hh: torch.Tensor, keep: bool):
    """(states [T+1,B,H], gates_rz [T,B,2H], reset_state [T,B,H], candidate [T,B,H]) of the
    scan; the last three are None unless ``keep`` (inputs contiguous, one dtype)."""
    steps, batch, hidden3 = projection.shape
    hidden = hidden3 // 3
    states = projection.new_empty(steps + 1, batch, hidden)
    kept = [projection.new_empty(steps, batch, size) for size in (2 * hidden, hidden, hidden)] if keep else [None] * 3
    function = getattr(_load()[0], f"mcgru_scan_forward_{DTYPES[projection.dtype]}")
    function(*map(_address, (projection, bias, w_hrz, w_hh, states, *kept)), steps, batch, hidden, int(keep),
             torch.get_num_threads())
    return (states, *kept)


def backward(grad_states, states, gates_rz, candidate, w_hrz, w_hh) -> tuple[torch.Tensor, torch.Tensor]:
    """(∂L/∂projection [T,B,3H], ∂L/∂bias [B,3H]) from ∂L/∂states [T,B,H] and what `forward` kept."""
    steps, batch, hidden = grad_states.shape
    grad_projection = grad_states.new_empty(steps, batch, 3 * hidden)
    grad_bias = grad_states.new_empty(batch, 3 * hidden)
    function = getattr(_load()[0], f"mcgru_scan_backward_{DTYPES[grad_states.dtype]}")
    function(*map(_address, (grad_states, states, gates_rz, candidate, w_hrz, w_hh, grad_projection, grad_bias)),
             steps, batch, hidden, torch.get_num_threads())
    return grad_projection, grad_bias


class CompiledMCGRUScan(torch.autograd.Function):
    """`_MCGRUScan`'s function with the time loop compiled, the bias added inside it.

    forward(projection [T,B,3H], bias [B,3H], w_hrz [2H,H], w_hh [H,H], keep_for_backward)
    -> states [T,B,H], h_0 = 0: `_MCGRUScan` of gates_x = projection + bias. projection holds
    W_xr x, W_xz x, W_xh x of every step, bias b_r, b_z and S + b_h of each sample (S of eq. 4);
    w_hrz stacks W_hr over W_hz. Requires `supports(...)`. Adding the bias in the loop spares a
    pass over [T,B,3H] forward and its sum over T backward.
    """

    @staticmethod
    def forward(ctx, projection, bias, w_hrz, w_hh, keep_for_backward):
        w_hrz, w_hh = w_hrz.detach().contiguous(), w_hh.detach().contiguous()
        states, gates_rz, reset_state, candidate = forward(
            projection.detach().contiguous(), bias.detach().contiguous(), w_hrz, w_hh, bool(keep_for_backward))
        if keep_for_backward:
            ctx.save_for_backward(states, gates_rz, reset_state, candidate, w_hrz, w_hh)
        return states[1:]

    @staticmethod
    def backward(ctx, grad_states):
        states, gates_rz, reset_state, candidate, w_hrz, w_hh = ctx.saved_tensors
        steps, batch, hidden = candidate.shape
        grad_projection, grad_bias = backward(grad_states.contiguous(), states, gates_rz, candidate, w_hrz, w_hh)
        # weight gradients, summed over all steps in one product each
        flat = grad_projection.view(steps * batch, 3 * hidden)
        grad_w_hrz = flat[:, : 2 * hidden].t() @ states[:-1].reshape(steps * batch, hidden)
        grad_w_hh = flat[:, 2 * hidden :].t() @ reset_state.view(steps * batch, hidden)
        return grad_projection, grad_bias, grad_w_hrz, grad_w_hh, None
