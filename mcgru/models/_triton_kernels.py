"""Triton kernels of `mcgru.models.fused_scan` (imported from there, lazily: this imports triton).

Shapes and the design are in `mcgru.models.fused_scan`'s docstring. Tile sizes are constexpr:
BLOCK_B batch rows per program, BLOCK_H = hidden padded to a power of two >= 16 (masked).
"""

from __future__ import annotations

import triton
import triton.language as tl


@triton.jit
def _tanh(x):
    """`tanh` without libdevice (which Triton's interpreter lacks), ~5e-7 relative everywhere.

    An odd Taylor polynomial below |x| = 0.2 (truncation < 1e-9 relative), else
    sign(x) (1 − e^{-2|x|}) / (1 + e^{-2|x|}) (no cancellation there).
    """
    a = tl.abs(x)
    e = tl.exp(-2.0 * a)
    large = (1.0 - e) / (1.0 + e)
    x2 = x * x
    small = x * (1.0 + x2 * (-1.0 / 3.0 + x2 * (2.0 / 15.0 + x2 * (-17.0 / 315.0
                                                                      + x2 * (62.0 / 2835.0)))))
    return tl.where(a < 0.2, small, tl.where(x < 0, -large, large))


@triton.jit
def _forward_step(h, g_r, g_z, g_h, w_r, w_z, w_h, PRECISION: tl.constexpr):
    """One step: h = h_{t-1} [BLOCK_B, BLOCK_H] float32, g_* the three blocks of gates_x[t], w_* the
    transposed weight tiles -> (r, z, h̃, h_t)."""
    r = tl.sigmoid(g_r + tl.dot(h, w_r, input_precision=PRECISION))  # eq. 2
    z = tl.sigmoid(g_z + tl.dot(h, w_z, input_precision=PRECISION))  # eq. 3
    n = _tanh(g_h + tl.dot(r * h, w_h, input_precision=PRECISION))  # eq. 5
    return r, z, n, h + z * (n - h)  # eq. 6


# steps and batch stay run-time int32 scalars (no recompile per size, `.to(int64)` valid).
# Every step runs the same loop body: a step outside the loop would keep a second copy of the
# weight operands live across the loop (seen in the sm_90 build: a 9 KB stack of spills).
@triton.jit(do_not_specialize=["steps", "batch"])
def forward_kernel(
    gates_x_ptr,  # [T, B, 3H], any of DTYPES, contiguous
    w_hrz_ptr,  # [2H, H] float32: W_hr over W_hz
    w_hh_ptr,  # [H, H] float32
    states_ptr,  # [T + 1, B, H] float32 out: states[t + 1] = h_t (states[0] = 0, the caller's)
    act_ptr,  # [T, B, 3H] float32 out when KEEP: r, z, h̃
    steps,
    batch,
    hidden,
    BLOCK_B: tl.constexpr,
    BLOCK_H: tl.constexpr,
    KEEP: tl.constexpr,
    PRECISION: tl.constexpr,
):
    rows = tl.program_id(0) * BLOCK_B + tl.arange(0, BLOCK_B)  # [BLOCK_B]
    cols = tl.arange(0, BLOCK_H)  # [BLOCK_H]
    mask = (rows < batch)[:, None] & (cols < hidden)[None, :]  # [BLOCK_B, BLOCK_H]
    # transposed weight tiles, wt[k, j] = W[j, k], padding zero
    k, j = cols[:, None], cols[None, :]
    w_mask = (k < hidden) & (j < hidden)
    w_r = tl.load(w_hrz_ptr + j * hidden + k, mask=w_mask, other=0.0)
    w_z = tl.load(w_hrz_ptr + (j + hidden) * hidden + k, mask=w_mask, other=0.0)
    w_h = tl.load(w_hh_ptr + j * hidden + k, mask=w_mask, other=0.0)
    rows64 = rows.to(tl.int64)[:, None]
    gates_step = batch.to(tl.int64) * (3 * hidden)  # elements between two steps
    states_step = batch.to(tl.int64) * hidden
    first = gates_x_ptr + rows64 * (3 * hidden) + cols[None, :]  # gates_x[0], this tile
    act = act_ptr + rows64 * (3 * hidden) + cols[None, :]
    states = states_ptr + states_step + rows64 * hidden + cols[None, :]
    last = steps - 1
    h = tl.zeros([BLOCK_B, BLOCK_H], dtype=tl.float32)  # initial state
    g_r = tl.load(first, mask=mask, other=0.0).to(tl.float32)
    g_z = tl.load(first + hidden, mask=mask, other=0.0).to(tl.float32)
    g_h = tl.load(first + 2 * hidden, mask=mask, other=0.0).to(tl.float32)
    for t in range(steps):
        # step t+1's inputs load before step t's maths (the last step reloads itself, unused)
        ahead = first + tl.minimum(t + 1, last).to(tl.int64) * gates_step
        next_r = tl.load(ahead, mask=mask, other=0.0).to(tl.float32)
        next_z = tl.load(ahead + hidden, mask=mask, other=0.0).to(tl.float32)
        next_h = tl.load(ahead + 2 * hidden, mask=mask, other=0.0).to(tl.float32)
        r, z, n, h = _forward_step(h, g_r, g_z, g_h, w_r, w_z, w_h, PRECISION)
        tl.store(states, h, mask=mask)
        if KEEP:
            tl.store(act, r, mask=mask)
            tl.store(act + hidden, z, mask=mask)
            tl.store(act + 2 * hidden, n, mask=mask)
        g_r, g_z, g_h = next_r, next_z, next_h
        states += states_step
        act += gates_step


@triton.jit
def _backward_step(g, h, r, z, n, w_r, w_z, w_h, PRECISION: tl.constexpr):
    """One reversed step: g = ∂L/∂h_t [BLOCK_B, BLOCK_H], h = h_{t-1}, r, z, n step t's
    activations -> (∂L/∂ pre-activations of r, z, h̃, i.e. ∂L/∂gates_x[t]; ∂L/∂h_{t-1})."""
    d_n = g * z * (1.0 - n * n)  # ∂L/∂(pre-activation of h̃)
    d_z = g * (n - h) * z * (1.0 - z)  # ∂L/∂(pre-activation of z)
    d_rh = tl.dot(d_n, w_h, input_precision=PRECISION)  # ∂L/∂(r ⊙ h_{t-1})
    d_r = d_rh * h * r * (1.0 - r)  # ∂L/∂(pre-activation of r)
    grad_h = (g * (1.0 - z) + d_rh * r + tl.dot(d_r, w_r, input_precision=PRECISION)
              + tl.dot(d_z, w_z, input_precision=PRECISION))
    return d_r, d_z, d_n, grad_h


@triton.jit(do_not_specialize=["steps", "batch"])
def backward_kernel(
    grad_states_ptr,  # [T, B, H], any of DTYPES, contiguous: ∂L/∂h_t
    states_ptr,  # [T + 1, B, H] float32: states[t] = h_{t-1}, states[0] = 0
    act_ptr,  # [T, B, 3H] float32: r, z, h̃
    w_hrz_ptr,  # [2H, H] float32
    w_hh_ptr,  # [H, H] float32
    grad_gates_ptr,  # [T, B, 3H] float32 out: ∂L/∂gates_x
    steps,
    batch,
    hidden,
    BLOCK_B: tl.constexpr,
    BLOCK_H: tl.constexpr,
    PRECISION: tl.constexpr,
):
    rows = tl.program_id(0) * BLOCK_B + tl.arange(0, BLOCK_B)
    cols = tl.arange(0, BLOCK_H)
    mask = (rows < batch)[:, None] & (cols < hidden)[None, :]
    # weight tiles as stored, w[j, k] = W[j, k]: ∂L/∂(input of W) = ∂L/∂(output) @ W
    j, k = cols[:, None], cols[None, :]
    w_mask = (j < hidden) & (k < hidden)
    w_r = tl.load(w_hrz_ptr + j * hidden + k, mask=w_mask, other=0.0)
    w_z = tl.load(w_hrz_ptr + (j + hidden) * hidden + k, mask=w_mask, other=0.0)
    w_h = tl.load(w_hh_ptr + j * hidden + k, mask=w_mask, other=0.0)
    rows64 = rows.to(tl.int64)[:, None]
    gates_step = batch.to(tl.int64) * (3 * hidden)
    states_step = batch.to(tl.int64) * hidden
    wide = rows64 * (3 * hidden) + cols[None, :]  # offsets in a [B, 3H] step, this tile
    narrow = rows64 * hidden + cols[None, :]  # offsets in a [B, H] step
    last = steps.to(tl.int64) - 1
    act = act_ptr + wide + last * gates_step  # step T-1, moved back one step per iteration
    grad_gates = grad_gates_ptr + wide + last * gates_step
    # step t's inputs ∂L/∂h_t (grad_states[t]), h_{t-1} (states[t]) and r, z, h̃ (act[t])
    g = tl.load(grad_states_ptr + narrow + last * states_step, mask=mask, other=0.0).to(tl.float32)
    h = tl.load(states_ptr + narrow + last * states_step, mask=mask, other=0.0)
    r = tl.load(act, mask=mask, other=0.0)
    z = tl.load(act + hidden, mask=mask, other=0.0)
    n = tl.load(act + 2 * hidden, mask=mask, other=0.0)
    for i in range(steps):  # t = T-1-i
        # step t-1's inputs load before step t's maths (t = 0 reloads step 0, unused)
        behind = tl.maximum(steps - 2 - i, 0).to(tl.int64)
        next_g = tl.load(grad_states_ptr + narrow + behind * states_step, mask=mask,
                         other=0.0).to(tl.float32)
        next_h = tl.load(states_ptr + narrow + behind * states_step, mask=mask, other=0.0)
        next_r = tl.load(act_ptr + wide + behind * gates_step, mask=mask, other=0.0)
        next_z = tl.load(act_ptr + wide + behind * gates_step + hidden, mask=mask, other=0.0)
        next_n = tl.load(act_ptr + wide + behind * gates_step + 2 * hidden, mask=mask, other=0.0)
        d_r, d_z, d_n, grad_h = _backward_step(g, h, r, z, n, w_r, w_z, w_h, PRECISION)
        tl.store(grad_gates, d_r, mask=mask)
        tl.store(grad_gates + hidden, d_z, mask=mask)
        tl.store(grad_gates + 2 * hidden, d_n, mask=mask)
        g, h, r, z, n = grad_h + next_g, next_h, next_r, next_z, next_n
        grad_gates -= gates_step
