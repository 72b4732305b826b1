"""The MC-GRU recurrence (paper eq. 2, 3, 5, 6) as two fused Triton kernels, for CUDA tensors.

`mcgru.models.mcgru._MCGRUScan` runs the time loop in torch: about four kernel launches per
step forward and eight backward, ~36,000 small launches per training step at T = 1500 and two
layers. MC-GRU's reset-before-W_hh and its structural channel rule out cuDNN's GRU, so this
module runs the whole loop inside one kernel per direction:

- **Forward** (`forward_kernel`): a persistent program per tile of BLOCK_B = 16 batch rows.
  It loads W_hr^T, W_hz^T, W_hh^T from global memory once ([HP, HP] tiles, HP = hidden padded
  to a power of two >= 16, the padding masked to zero; Triton keeps them in shared memory, each
  step reads its `tl.dot` operands from there), keeps h_{t-1} [BLOCK_B, HP] in registers in
  float32, and
  for t = 0 .. T-1 reads the three pre-activation blocks of gates_x[t] (the layer's one input
  projection, S and the biases already in it), computes

      r = σ(g_r + h W_hr^T),  z = σ(g_z + h W_hz^T),  h̃ = tanh(g_h + (r ⊙ h) W_hh^T),
      h ← h + z ⊙ (h̃ − h)

  with three `tl.dot`s, and writes h_t (float32) and, when training, r, z, h̃ (float32,
  [T, B, 3H]) for the backward. The initial state is zero and the reset acts before W_hh:
  exactly `_MCGRUScan`'s function. Step t+1's loads are issued before step t's maths, so
  their memory latency hides behind the recurrence (nothing else overlaps in a serial loop).
- **Backward** (`backward_kernel`): the same tiling, the time loop reversed, W_hr, W_hz, W_hh
  loaded once; per step it forms ∂L/∂(pre-activations) of r, z, h̃ from the saved activations,
  writes them to grad_gates[t] (= ∂L/∂gates_x) and carries ∂L/∂h_{t-1} in registers through
  two recurrent `tl.dot`s plus the one of W_hh; step t-1's loads are prefetched likewise. The
  weight gradients are then two GEMMs over all steps in torch (cuBLAS), as the CPU backward
  does: ∂L/∂W_hrz = Σ_t g_rz[t]^T h_{t-1}, ∂L/∂W_hh = Σ_t g_h[t]^T (r_t ⊙ h_{t-1}).

Limits (anything outside them runs `_MCGRUScan`, the torch loop, which stays the reference):
- hidden size 1 .. MAX_HIDDEN = 128, power of two or not. The three [HP, HP] float32 weight
  tiles stay in shared memory for the whole loop: ~50 KB at HP = 64, ~200 KB at HP = 128, which
  fits an H100 (227 KB per block) but not an A100 (164 KB) or smaller GPUs, where those sizes
  fail to launch (OutOfResources) and fall back to the loop (below).
- gates_x float32, bfloat16 or float16 (autocast gives half precision); weights any of those.
  Arithmetic and the saved activations are float32 whatever the input dtype; the states come
  back in gates_x's dtype, the gradients in each input's dtype. float64 runs the torch loop.
- float32 inputs use IEEE float32 products (`input_precision="ieee"`: FMA, no TF32, so results
  match the CPU scan to ~1e-6 relative; `FLOAT32_PRECISION = "tf32x3"` is the faster option);
  half-precision inputs use TF32 tensor-core products, finer than their own rounding.
- batch: any size; rows are tiled by BLOCK_B = 16 (tl.dot needs >= 16 rows), the last tile
  masked. One program per tile: B = 64 runs 4 programs, so small batches leave most of a big
  GPU idle; the loop is latency-bound, not throughput-bound.
- memory for training: the saved activations, 4 float32 values per step, row and hidden unit
  (states and r, z, h̃), as the CPU scan keeps.
- launch configuration: BLOCK_B = 16 and `WARPS` (warps per program by precision and padded
  hidden size) are chosen from sm_90 builds made without a GPU (the fewest warps whose time loop
  has no register spills), not from GPU timings yet; `scripts/gpu_check.py` times
  alternatives. A kernel that fails to compile on a GPU (Triton's CompilationError or
  OutOfResources) is refused for that size and dtype with a warning, and the torch loop runs
  instead. No CUDA-graph variant of the loop exists yet.

triton is imported only when a CUDA tensor first reaches `MCGRULayer` (module
`mcgru.models._triton_kernels`); where it is not importable, `available()` is False,
`unavailable_reason()` says why, and CUDA runs the torch loop (a warning once). Tests run these
kernels on CPU tensors under Triton's interpreter (`TRITON_INTERPRET=1`, set before triton is
imported) through `mcgru.models.mcgru.SCAN = "triton"`.
"""

from __future__ import annotations

import functools
import warnings

import torch

MAX_HIDDEN = 128
"""Largest hidden size the fused kernels take (register pressure of three [HP, HP] tiles)."""
BLOCK_B = 16
"""Batch rows per program (>= 16, a power of two: tl.dot's minimum tile)."""
NUM_WARPS: int | None = None
"""Warps per program; None: `WARPS[precision][padded hidden]`."""
FLOAT32_PRECISION = "ieee"
"""`tl.dot` precision for float32 gates_x: "ieee" (exact float32 products, the default) or
"tf32x3" (three TF32 tensor-core products, about twice fewer instructions per step on sm_90;
its accuracy against the CPU scan is measured by scripts/gpu_check.py, not yet on a GPU)."""
HALF_PRECISION = "tf32"
"""`tl.dot` precision for bf16/fp16 gates_x (TF32 products: finer than the inputs' rounding)."""
WARPS = {
    "ieee": {16: 4, 32: 8, 64: 16, 128: 32},
    "tf32": {16: 4, 32: 4, 64: 8, 128: 16},
    "tf32x3": {16: 4, 32: 4, 64: 8, 128: 16},
}
"""Warps per program by dot precision and padded hidden size: the fewest at which the sm_90
build keeps the time loop free of register spills (local-memory loads and stores), read off
`triton.compile(..., target=GPUTarget("cuda", 90, 32))` on a machine without a GPU. Fewer warps
spill massively for float32 FMA dots (a 6 KB stack per thread at hidden 64, 4 warps)."""
DTYPES = (torch.float32, torch.bfloat16, torch.float16)
"""Dtypes of gates_x the kernels accept."""


@functools.cache
def _load() -> tuple[object, str]:
    """(the module of Triton kernels, "") or (None, why triton cannot be used); imports once."""
    try:
        from mcgru.models import _triton_kernels
    except Exception as err:  # noqa: BLE001 — any import failure (absent, broken install)
        return None, f"triton is not importable ({type(err).__name__}: {err})"
    return _triton_kernels, ""


def available() -> bool:
    """Whether triton imports here (it is imported by the first call)."""
    return _load()[0] is not None


def unavailable_reason() -> str:
    """Why the fused scan cannot run here; "" where it can."""
    return _load()[1]


_refused: dict[tuple[int, torch.dtype], str] = {}
"""(hidden, dtype) whose kernels failed to compile here -> the reason."""


def supports(gates_x: torch.Tensor, *weights: torch.Tensor) -> bool:
    """Whether the fused scan takes these tensors: triton present, size and dtypes in the limits."""
    hidden = gates_x.shape[-1] // 3
    return (gates_x.dim() == 3 and 1 <= hidden <= MAX_HIDDEN and gates_x.dtype in DTYPES
            and all(w.dtype in DTYPES for w in weights) and (hidden, gates_x.dtype) not in _refused
            and available())


def launch_errors() -> tuple[type[Exception], ...]:
    """Triton's errors that mean "this kernel cannot run on this GPU" (not a bug of the caller)."""
    if not available():
        return ()
    from triton.compiler.errors import CompilationError
    from triton.runtime.errors import OutOfResources

    return (CompilationError, OutOfResources)


def refuse(gates_x: torch.Tensor, err: Exception) -> None:
    """Remember that the kernels failed for gates_x's hidden size and dtype, and warn once."""
    key = (gates_x.shape[-1] // 3, gates_x.dtype)
    _refused[key] = f"{type(err).__name__}: {err}"
    warnings.warn(f"fused MC-GRU scan unavailable for hidden {key[0]}, {key[1]} "
                  f"({_refused[key].splitlines()[0]}); the torch loop runs instead",
                  RuntimeWarning, stacklevel=3)


def _block_hidden(hidden: int) -> int:
    """Hidden size padded to a power of two >= 16 (tl.dot's minimum)."""
    return max(16, 1 << (hidden - 1).bit_length())


def launch_options(dtype: torch.dtype, hidden: int) -> dict:
    """Constexprs and num_warps of both kernels for gates_x of `dtype` and `hidden` units."""
    block_h = _block_hidden(hidden)
    precision = FLOAT32_PRECISION if dtype == torch.float32 else HALF_PRECISION
    warps = NUM_WARPS if NUM_WARPS is not None else WARPS[precision][block_h]
    return dict(BLOCK_B=BLOCK_B, BLOCK_H=block_h, PRECISION=precision, num_warps=warps)


_SIGNATURE_DTYPES = {torch.float32: "fp32", torch.bfloat16: "bf16", torch.float16: "fp16"}


def compile_for(dtype: torch.dtype, hidden: int, keep: bool = True, arch: int = 90,
                **options) -> dict:
    """Build both kernels ahead of time for CUDA compute capability `arch` (no GPU needed).

    The launch options are `launch_options(dtype, hidden)`, overridden by `options` (BLOCK_B,
    PRECISION, num_warps). Returns {"forward": CompiledKernel, "backward": CompiledKernel}: their
    `.asm` holds ttgir, ptx and cubin, `.metadata.shared` the shared memory. Tests use it to
    check that the kernels build for a GPU and keep their time loop free of register spills.
    """
    import triton
    from triton.backends.compiler import GPUTarget
    from triton.compiler import ASTSource

    kernels = _load()[0]
    if kernels is None:
        raise RuntimeError(unavailable_reason())
    constants = {**launch_options(dtype, hidden), **options}
    num_warps = constants.pop("num_warps")
    gates, f32 = f"*{_SIGNATURE_DTYPES[dtype]}", "*fp32"
    scalars = {"steps": "i32", "batch": "i32", "hidden": "i32"}
    signatures = {
        "forward": {"gates_x_ptr": gates, "w_hrz_ptr": f32, "w_hh_ptr": f32, "states_ptr": f32,
                    "act_ptr": f32, **scalars},
        "backward": {"grad_states_ptr": gates, "states_ptr": f32, "act_ptr": f32, "w_hrz_ptr": f32,
                     "w_hh_ptr": f32, "grad_gates_ptr": f32, **scalars},
    }
    built = {}
    for name, signature in signatures.items():
        constexprs = {**constants, **({"KEEP": keep} if name == "forward" else {})}
        source = ASTSource(fn=getattr(kernels, f"{name}_kernel"),
                           signature={**signature, **dict.fromkeys(constexprs, "constexpr")},
                           constexprs=constexprs)
        built[name] = triton.compile(source, target=GPUTarget("cuda", arch, 32),
                                     options={"num_warps": num_warps})
    return built


class _Device:
    """`with torch.cuda.device(...)` for CUDA tensors (kernels launch on the current device)."""

    def __init__(self, tensor: torch.Tensor):
        self.context = torch.cuda.device(tensor.device) if tensor.is_cuda else None

    def __enter__(self):
        if self.context is not None:
            self.context.__enter__()

    def __exit__(self, *exc):
        if self.context is not None:
            self.context.__exit__(*exc)


class FusedMCGRUScan(torch.autograd.Function):
    """`_MCGRUScan`'s function in two Triton kernels: same arguments, same result.

    forward(gates_x [T,B,3H], w_hrz [2H,H], w_hh [H,H], keep_for_backward) -> states [T,B,H]
    in gates_x's dtype; the initial state is zero. gates_x[..., 0:H], [H:2H], [2H:3H] hold W_xr x + b_r,
    W_xz x + b_z and W_xh x + S + b_h; w_hrz stacks W_hr over W_hz. Requires `supports(...)`.
    """

    @staticmethod
    def forward(ctx, gates_x, w_hrz, w_hh, keep_for_backward):
        steps, batch, hidden3 = gates_x.shape
        hidden = hidden3 // 3
        gates_x = gates_x.contiguous()
        w_hrz32, w_hh32 = w_hrz.detach().float().contiguous(), w_hh.detach().float().contiguous()
        states = gates_x.new_empty(steps + 1, batch, hidden, dtype=torch.float32)
        states[0] = 0  # the initial state; states[t + 1] = h_t
        act = gates_x.new_empty(steps if keep_for_backward else 1, batch, hidden3,
                                dtype=torch.float32)
        options = launch_options(gates_x.dtype, hidden)
        with _Device(gates_x):
            _load()[0].forward_kernel[(-(-batch // options["BLOCK_B"]),)](
                gates_x, w_hrz32, w_hh32, states, act, steps, batch, hidden,
                KEEP=bool(keep_for_backward), **options)
        if keep_for_backward:
            ctx.save_for_backward(states, act, w_hrz32, w_hh32)
            ctx.dtypes = (gates_x.dtype, w_hrz.dtype, w_hh.dtype)
            ctx.options = options
        return states[1:].to(gates_x.dtype)

    @staticmethod
    def backward(ctx, grad_states):
        states, act, w_hrz32, w_hh32 = ctx.saved_tensors
        steps, batch, hidden = grad_states.shape
        grad_states = grad_states.contiguous()
        grad_gates = grad_states.new_empty(steps, batch, 3 * hidden, dtype=torch.float32)
        with _Device(grad_states):
            _load()[0].backward_kernel[(-(-batch // ctx.options["BLOCK_B"]),)](
                grad_states, states, act, w_hrz32, w_hh32, grad_gates, steps, batch, hidden,
                **ctx.options)
        # weight gradients, summed over all steps in one product each
        with torch.autocast(states.device.type, enabled=False):
            previous = states[:-1].reshape(-1, hidden)  # h_{t-1}, [T·B, H]
            flat = grad_gates.view(-1, 3 * hidden)
            reset_state = act[..., :hidden].reshape(-1, hidden) * previous  # r_t ⊙ h_{t-1}
            grad_w_hrz = flat[:, : 2 * hidden].t() @ previous  # [2H, H]
            grad_w_hh = flat[:, 2 * hidden :].t() @ reset_state  # [H, H]
        gates_dtype, w_hrz_dtype, w_hh_dtype = ctx.dtypes
        return (grad_gates.to(gates_dtype), grad_w_hrz.to(w_hrz_dtype), grad_w_hh.to(w_hh_dtype),
                None)
