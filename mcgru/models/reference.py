"""MC-GRU written literally from the paper (eq. 2-6), step by step: the reference the fast network
is tested against (tests/test_models.py, outputs and gradients to 1e-10 in float64) and timed
against (`mcgru.bench`'s ``naive_mcgru``)."""

from __future__ import annotations

import torch

from mcgru.models.mcgru import MCGRU


def reference_forward(net: MCGRU, ground_motion: torch.Tensor, structure: torch.Tensor) -> torch.Tensor:
    """``net``'s output computed by eq. 2-6 one time step at a time, with its weights unpacked from
    the layout `mcgru.models.mcgru.MCGRULayer` documents; autograd runs through every step.

    ground_motion [B, T, I], structure [B, 2] (mass, stiffness) -> [B, T, output_size]. With
    ``structure_gates`` S has a part for each gate, S_r and S_z added inside eq. 2 and 3.
    """
    mass, stiffness = structure[:, 0:1], structure[:, 1:2]
    inputs = ground_motion  # [B, T, I]
    for layer in net.layers:
        W_xr, W_xz, W_xh = layer.weight_x.chunk(3)
        b_r, b_z, b_h = layer.bias_x.chunk(3)
        W_hr, W_hz = layer.weight_hrz.chunk(2)
        W_hh = layer.weight_hh
        W_mh, W_sh = layer.weight_s[:, 0:1], layer.weight_s[:, 1:2]
        b_s = layer.bias_s
        h = torch.zeros(ground_motion.shape[0], layer.hidden_size, dtype=ground_motion.dtype,
                        device=ground_motion.device)
        outputs = []
        for t in range(inputs.shape[1]):
            x = inputs[:, t]
            S = stiffness @ W_sh.T + mass @ W_mh.T + b_s  # eq. 4
            S_r, S_z, S = S.chunk(3, dim=1) if layer.structure_gates else (0, 0, S)  # the option: gates too
            r = torch.sigmoid(x @ W_xr.T + h @ W_hr.T + b_r + S_r)  # eq. 2
            z = torch.sigmoid(x @ W_xz.T + h @ W_hz.T + b_z + S_z)  # eq. 3
            candidate = torch.tanh(x @ W_xh.T + (r * h) @ W_hh.T + S + b_h)  # eq. 5
            h = (1 - z) * h + z * candidate  # eq. 6
            outputs.append(h)
        inputs = torch.stack(outputs, dim=1)  # [B, T, H]
        if layer is not net.layers[-1]:
            inputs = net.dropout(inputs)
    return net.head(inputs)
