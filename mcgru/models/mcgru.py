"""MC-GRU network: stacked multi-channel GRU layers (paper eq. 2-6) and a linear displacement head.

One layer, at time t (x_t its input, h_{t-1} its previous hidden state, k / m stiffness / mass):

    r_t = σ(W_xr x_t + W_hr h_{t-1} + b_r)                       (eq. 2)
    z_t = σ(W_xz x_t + W_hz h_{t-1} + b_z)                       (eq. 3)
    S   = W_sh k + W_mh m + b_s                                  (eq. 4)
    h̃_t = tanh(W_xh x_t + W_hh (r_t ⊙ h_{t-1}) + S + b_h)        (eq. 5)
    h_t = (1 − z_t) ⊙ h_{t-1} + z_t ⊙ h̃_t                        (eq. 6)

The reset gate acts *before* W_hh (unlike cuDNN's GRU) and S enters the candidate only. Each
layer has its own W_sh, W_mh, b_s; layer l > 1 takes layer l − 1's hidden states as x_t.

Option ``structure_gates`` (not the paper's): S = W_s [k, m] + b_s is [3H] and enters the reset
and update gates too, S_r in eq. 2 and S_z in eq. 3, so the structure sets how fast each unit
forgets (the time scale of its response) as GRU+static's gates can, not only what it adds.

Implementation for speed: S is constant in time, so it is a per-sample bias of the candidate;
the input projections of all time steps are one matrix product; only the two recurrent
products stay inside the time loop, which runs in a custom autograd function with a
hand-written backward (back-propagation through time) so autograd holds one node per layer
instead of ~10 per time step. Weight gradients are summed over time in one product after the
loop. Tensors inside a layer are time-major, [T, B, F].

The torch loop costs ~28 ATen calls per step (two layers, forward and backward): ~36,000 small
kernel launches per training step on CUDA (T = 1500), as many dispatches of [B, H]-sized work
on a CPU. So `MCGRULayer` runs the whole time loop in one compiled piece where it can (`SCAN`):
on CUDA `mcgru.models.fused_scan.FusedMCGRUScan` (two Triton kernels), on a CPU
`mcgru.models.cpu_scan.CompiledMCGRUScan` (C++ built on first use); their docstrings give the
design and limits. Outside those limits, where neither can be built, and with `SCAN = "loop"`,
`_MCGRUScan` runs: the torch loop, the fallback and the reference.
"""

from __future__ import annotations

import math
import warnings

import torch
from torch import nn

from mcgru.models import cpu_scan, fused_scan  # triton / the C++ build: only when a tensor asks

SCANS = ("auto", "loop", "triton")
SCAN = "auto"
"""Which scan `MCGRULayer` runs: "auto" (default) the Triton scan on CUDA tensors and the
compiled C++ scan on CPU tensors, each where it applies, the torch loop otherwise; "loop" the
torch loop everywhere (the benchmark's baseline, the reference); "triton" the Triton scan on CPU
tensors too (tests only: needs TRITON_INTERPRET=1, and is slow)."""


def check_sizes(**sizes: int) -> None:
    """Raise ValueError naming the first size argument that is not an integer >= 1."""
    for name, value in sizes.items():
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise ValueError(f"{name} must be an integer >= 1, got {value!r}")


def check_inputs(ground_motion: torch.Tensor, structure: torch.Tensor, input_size: int,
                 structure_size: int) -> None:
    """Raise ValueError unless ground_motion is [B, T >= 1, input_size], structure [B, S]."""
    shape = ground_motion.shape
    if ground_motion.dim() != 3 or shape[1] < 1 or shape[2] != input_size:
        raise ValueError(f"ground_motion must be [batch, time >= 1, {input_size}] (batch first), "
                         f"got {list(ground_motion.shape)}")
    if structure.shape != (ground_motion.shape[0], structure_size):
        raise ValueError(f"structure must be [batch = {ground_motion.shape[0]}, {structure_size}] "
                         f"(the structure features), got {list(structure.shape)}")


def check_network(*, dropout: float, **sizes: int) -> None:
    """The constructor arguments every registered network shares: sizes >= 1, 0 <= dropout < 1."""
    check_sizes(**sizes)
    if isinstance(dropout, bool) or not isinstance(dropout, (int, float)) or not 0 <= dropout < 1:
        raise ValueError(f"dropout must be a number in [0, 1), got {dropout!r}")


class _MCGRUScan(torch.autograd.Function):
    """The recurrence of eq. 2, 3, 5, 6 given the precomputed input-side pre-activations.

    forward(gates_x [T,B,3H], w_hrz [2H,H], w_hh [H,H], keep_for_backward) -> states [T,B,H],
    h_0 = 0; with ``keep_for_backward`` False (inference) the gates are overwritten each step.
    gates_x[..., 0:H], [H:2H], [2H:3H] hold W_xr x + b_r, W_xz x + b_z and W_xh x + S + b_h;
    w_hrz stacks W_hr over W_hz.
    """

    @staticmethod
    def forward(ctx, gates_x, w_hrz, w_hh, keep_for_backward):
        steps, batch, hidden3 = gates_x.shape
        hidden = hidden3 // 3
        kept = steps if keep_for_backward else 1
        states = gates_x.new_zeros(steps + 1, batch, hidden)  # states[t] = h_{t-1}
        gates_rz = gates_x.new_empty(kept, batch, 2 * hidden)  # σ(·) of eq. 2-3: [r, z]
        reset_state = gates_x.new_empty(kept, batch, hidden)  # r ⊙ h_{t-1}
        candidate = gates_x.new_empty(kept, batch, hidden)  # h̃ of eq. 5
        w_hrz_t, w_hh_t = w_hrz.t().contiguous(), w_hh.t().contiguous()  # faster small GEMMs
        for t in range(steps):
            h, i = states[t], t if keep_for_backward else 0
            rz = torch.addmm(gates_x[t, :, : 2 * hidden], h, w_hrz_t, out=gates_rz[i]).sigmoid_()
            torch.mul(rz[:, :hidden], h, out=reset_state[i])
            n = torch.addmm(gates_x[t, :, 2 * hidden :], reset_state[i], w_hh_t, out=candidate[i])
            n.tanh_()
            torch.lerp(h, n, rz[:, hidden:], out=states[t + 1])  # eq. 6
        if keep_for_backward:
            ctx.save_for_backward(states, gates_rz, reset_state, candidate, w_hrz, w_hh)
        return states[1:]

    @staticmethod
    def backward(ctx, grad_states):
        states, gates_rz, reset_state, candidate, w_hrz, w_hh = ctx.saved_tensors
        steps, batch, hidden = candidate.shape
        previous = states[:-1]
        reset, update = gates_rz[..., :hidden], gates_rz[..., hidden:]
        # factors of the local derivatives that do not depend on the incoming gradient
        d_zn = torch.stack(  # ∂h_t/∂(pre-activations of z, h̃) per unit of ∂L/∂h_t
            ((candidate - previous) * update * (1 - update), update * (1 - candidate.square())),
            dim=2,
        )  # [T, B, 2, H]
        d_r = previous * reset * (1 - reset)  # ∂(r ⊙ h)/∂(pre-activation of r) per unit
        keep = 1 - update  # ∂h_t/∂h_{t-1}, direct path
        grad_gates = grad_states.new_empty(steps, batch, 3 * hidden)  # ∂L/∂gates_x
        grad_h = grad_states[-1].clone()
        grad_reset_state = grad_states.new_empty(batch, hidden)
        for t in range(steps - 1, -1, -1):
            g = grad_gates[t]
            torch.mul(grad_h.unsqueeze(1), d_zn[t], out=g[:, hidden:].view(batch, 2, hidden))
            torch.mm(g[:, 2 * hidden :], w_hh, out=grad_reset_state)
            torch.mul(grad_reset_state, d_r[t], out=g[:, :hidden])
            if t == 0:
                break
            direct = torch.addcmul(grad_states[t - 1], grad_h, keep[t])
            direct.addcmul_(grad_reset_state, reset[t])
            grad_h = torch.addmm(direct, g[:, : 2 * hidden], w_hrz)
        flat = grad_gates.view(steps * batch, 3 * hidden)
        grad_w_hrz = flat[:, : 2 * hidden].t() @ previous.reshape(steps * batch, hidden)
        grad_w_hh = flat[:, 2 * hidden :].t() @ reset_state.view(steps * batch, hidden)
        return grad_gates, grad_w_hrz, grad_w_hh, None


_warned: set[str] = set()
"""The fused scans whose absence was already announced (one warning per process)."""


def _warn_once(scan: str, message: str) -> None:
    if scan not in _warned:
        _warned.add(scan)
        warnings.warn(message, RuntimeWarning, stacklevel=4)


def _fused_scan(gates_x: torch.Tensor, *weights: torch.Tensor):
    """The fused scan that applies to these tensors (`SCAN`): `FusedMCGRUScan` (Triton) or
    `CompiledMCGRUScan` (C++), or None for the torch loop. triton is imported only when a CUDA
    tensor (or ``SCAN = "triton"``) asks for it, the C++ scan built only when a CPU tensor does."""
    if SCAN not in SCANS:
        raise ValueError(f"mcgru.models.mcgru.SCAN = {SCAN!r} is not valid; valid: {', '.join(SCANS)}")
    if SCAN == "loop":
        return None
    if gates_x.is_cuda or SCAN == "triton":
        if not fused_scan.available():
            _warn_once("triton", f"MC-GRU runs its torch time loop on CUDA, slowly: "
                                 f"{fused_scan.unavailable_reason()}; `pip install mcgru[gpu]` brings it")
            return None
        return fused_scan.FusedMCGRUScan if fused_scan.supports(gates_x, *weights) else None
    if gates_x.device.type != "cpu" or gates_x.dtype not in cpu_scan.DTYPES:
        return None  # other devices, autocast's half precision: the loop
    if not cpu_scan.available():
        _warn_once("cpu", f"MC-GRU runs its torch time loop on the CPU, about 3x slower: "
                          f"{cpu_scan.unavailable_reason()}")
        return None
    return cpu_scan.CompiledMCGRUScan if cpu_scan.supports(gates_x, *weights) else None


class MCGRULayer(nn.Module):
    """One MC-GRU layer (eq. 2-6) over a whole sequence.

    Parameters (packed, rows in the order reset, update, candidate):
    ``weight_x`` [3H, I] = [W_xr; W_xz; W_xh], ``bias_x`` [3H] = [b_r; b_z; b_h],
    ``weight_hrz`` [2H, H] = [W_hr; W_hz], ``weight_hh`` [H, H] = W_hh,
    ``weight_s`` [H, structure_size] = [W_mh, W_sh] (columns follow the structure vector,
    (mass, stiffness)), ``bias_s`` [H] = b_s; with ``structure_gates`` [3H, structure_size] and
    [3H], rows in the order reset, update, candidate. Initialised like ``nn.GRU``: U(±1/√H).
    """

    def __init__(self, input_size: int, hidden_size: int, structure_size: int = 2, structure_gates: bool = False):
        super().__init__()
        check_sizes(input_size=input_size, hidden_size=hidden_size, structure_size=structure_size)
        self.hidden_size, self.structure_gates = hidden_size, structure_gates
        rows = (3 if structure_gates else 1) * hidden_size
        self.weight_x = nn.Parameter(torch.empty(3 * hidden_size, input_size))
        self.bias_x = nn.Parameter(torch.empty(3 * hidden_size))
        self.weight_hrz = nn.Parameter(torch.empty(2 * hidden_size, hidden_size))
        self.weight_hh = nn.Parameter(torch.empty(hidden_size, hidden_size))
        self.weight_s = nn.Parameter(torch.empty(rows, structure_size))
        self.bias_s = nn.Parameter(torch.empty(rows))
        self.reset_parameters()

    def reset_parameters(self) -> None:
        bound = 1.0 / math.sqrt(self.hidden_size)
        for parameter in self.parameters():
            nn.init.uniform_(parameter, -bound, bound)

    def forward(self, x: torch.Tensor, structure: torch.Tensor) -> torch.Tensor:
        """`x` [T, B, I] (time-major), `structure` [B, structure_size] -> hidden states [T, B, H]."""
        hidden = self.hidden_size
        s = nn.functional.linear(structure, self.weight_s, self.bias_s)  # eq. 4, [B, H] ([B, 3H]: gates too)
        if not self.structure_gates:  # S enters the candidate only
            s = torch.cat((s.new_zeros(s.shape[0], 2 * hidden), s), dim=1)
        bias = self.bias_x + s  # [B, 3H]
        projection = nn.functional.linear(x, self.weight_x)  # all steps, [T, B, 3H]
        keep_for_backward = torch.is_grad_enabled() and any(
            t.requires_grad for t in (projection, bias, self.weight_hrz, self.weight_hh))
        fused = _fused_scan(projection, self.weight_hrz, self.weight_hh)
        if fused is cpu_scan.CompiledMCGRUScan:  # adds the bias inside its loop
            return fused.apply(projection, bias, self.weight_hrz, self.weight_hh, keep_for_backward)
        gates_x = projection.add_(bias)
        if fused is not None:  # Triton: float32 weights and arithmetic whatever gates_x's dtype
            try:
                return fused.apply(gates_x, self.weight_hrz, self.weight_hh, keep_for_backward)
            except fused_scan.launch_errors() as err:  # cannot compile on this GPU: the loop
                fused_scan.refuse(gates_x, err)
        # under autocast gates_x comes in half precision: the recurrence runs in that dtype
        w_hrz, w_hh = self.weight_hrz.to(gates_x.dtype), self.weight_hh.to(gates_x.dtype)
        return _MCGRUScan.apply(gates_x, w_hrz, w_hh, keep_for_backward)


class MCGRU(nn.Module):
    """MC-GRU network (paper Fig. 3): stacked MC-GRU layers, then a linear head per time step.

    forward(ground_motion [B, T, input_size], structure [B, structure_size] (normalised mass,
    stiffness)) -> displacement [B, T, output_size]. ``dropout`` acts between layers;
    ``structure_gates``: the structure enters the gates too (`MCGRULayer`; the paper: False).
    """

    def __init__(
        self,
        hidden_size: int = 64,
        num_layers: int = 2,
        dropout: float = 0.0,
        input_size: int = 1,
        structure_size: int = 2,
        output_size: int = 1,
        structure_gates: bool = False,
    ):
        super().__init__()
        check_network(hidden_size=hidden_size, num_layers=num_layers, dropout=dropout,
                      input_size=input_size, structure_size=structure_size, output_size=output_size)
        self.input_size, self.structure_size = input_size, structure_size
        self.layers = nn.ModuleList(
            MCGRULayer(input_size if i == 0 else hidden_size, hidden_size, structure_size, structure_gates)
            for i in range(num_layers)
        )
        self.dropout = nn.Dropout(dropout)
        self.head = nn.Linear(hidden_size, output_size)

    def forward(self, ground_motion: torch.Tensor, structure: torch.Tensor) -> torch.Tensor:
        check_inputs(ground_motion, structure, self.input_size, self.structure_size)
        h = ground_motion.transpose(0, 1)  # [T, B, I]
        for i, layer in enumerate(self.layers):
            if i > 0:
                h = self.dropout(h)
            h = layer(h, structure)
        return self.head(h).transpose(0, 1)  # [B, T, output_size]
