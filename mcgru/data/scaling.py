"""Normalisation of the network's inputs and output to [-1, 1], fitted on the training split only.

* ``ground_motion`` and ``response``: x / s with s = max |x| over the training samples
  (sign-preserving, 0 stays 0).
* ``structure`` [.., 2] (mass, stiffness): per column 2 (x - min) / (max - min) - 1 over the
  training structures; a column with a single value (one training structure, the fixed-structure
  baselines) maps to 0 and back to that value. With ``structure_log`` the same map acts on
  log(x): for the column, whose stiffness spans 16-336 MN/m (k ∝ 1/H³), a linear map puts the
  flexible columns, which respond most, within 5 % of -1; in log coordinates they spread evenly,
  and the natural frequency log ω = (log k − log m) / 2 is a linear function of the inputs.

Validation and test values may fall outside [-1, 1] (Table 2 spans more than Table 1): they
are scaled with the training statistics, never refitted. `Scalers` is an `nn.Module` whose
buffers are the statistics: they live in the LightningModule's state dict and so in every
checkpoint (plain tensors: torch >= 2.6 loads them with ``weights_only=True``).
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

NAMES = ("ground_motion", "structure", "response")
STRUCTURE_SCALINGS = ("linear", "log")


class Scalers(nn.Module):
    """Invertible [-1, 1] scalings of `NAMES`, on torch tensors and numpy arrays alike.

    An `nn.Module` whose state is five float64 / bool buffers (``ground_motion_scale``,
    ``response_scale``, ``structure_min`` [S], ``structure_max`` [S], ``structure_log``), so it
    travels in the state dict of the module that holds it (`mcgru.lightning_module.SurrogateModule`)
    and in any checkpoint of it. ``Scalers(structure_size=2)`` is the identity, to be filled by
    `load_state_dict` or `copy_`.
    """

    def __init__(self, ground_motion_scale: float = 1.0, response_scale: float = 1.0, structure_min=None,
                 structure_max=None, structure_log: bool = False, *, structure_size: int = 2):
        super().__init__()
        for name, value in (("ground_motion_scale", ground_motion_scale), ("response_scale", response_scale)):
            if not (np.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be finite and > 0, got {value!r}")
        low = np.full(structure_size, -1.0) if structure_min is None else np.asarray(structure_min, np.float64)
        high = np.ones(structure_size) if structure_max is None else np.asarray(structure_max, np.float64)
        low, high = low.reshape(-1), high.reshape(-1)
        if low.shape != high.shape or np.any(high < low):
            raise ValueError("structure_min and structure_max must have one shape and min <= max")
        if structure_log and np.any(low <= 0):
            raise ValueError("structure_log needs structures > 0")
        self.register_buffer("ground_motion_scale", torch.tensor(float(ground_motion_scale), dtype=torch.float64))
        self.register_buffer("response_scale", torch.tensor(float(response_scale), dtype=torch.float64))
        self.register_buffer("structure_min", torch.tensor(low, dtype=torch.float64))
        self.register_buffer("structure_max", torch.tensor(high, dtype=torch.float64))
        self.register_buffer("structure_log", torch.tensor(bool(structure_log)))

    @classmethod
    def fit(cls, ground_motion_peaks, structures, responses, structure_log: bool = False) -> Scalers:
        """Fit on training data.

        Args:
            ground_motion_peaks: [N] max |ground acceleration| (m/s²) of each training sample.
            structures: [n_s, 2] (mass kg, stiffness N/m) of the training structures.
            responses: [N, T] training displacements (m), NaN on invalid steps.
            structure_log: map log(mass), log(stiffness) instead of mass, stiffness.
        """
        return cls(np.max(np.abs(ground_motion_peaks)), np.nanmax(np.abs(responses)),
                   np.min(structures, axis=0), np.max(structures, axis=0), structure_log)

    @classmethod
    def from_state(cls, state: dict) -> Scalers:
        """Rebuild from a `state_dict` (tensors, arrays or floats); ``structure_log`` may be absent."""
        def plain(key):
            if key not in state:
                raise ValueError(f"scaler state lacks {key!r}; it needs ground_motion_scale, response_scale, "
                                 "structure_min, structure_max")
            value = state[key]
            return value.detach().cpu().double().numpy() if isinstance(value, torch.Tensor) else np.asarray(value, float)

        return cls(float(plain("ground_motion_scale")), float(plain("response_scale")), plain("structure_min"),
                   plain("structure_max"), bool(state.get("structure_log", False)))

    def _affine(self, name: str):
        """(offset, scale) float64 arrays with normalized = (x - offset) / scale; a degenerate
        structure column has scale inf."""
        if name == "ground_motion":
            return np.zeros(1), np.array([float(self.ground_motion_scale)])
        if name == "response":
            return np.zeros(1), np.array([float(self.response_scale)])
        if name == "structure":
            low, high = self.structure_min.cpu().numpy(), self.structure_max.cpu().numpy()
            if self._logged(name):
                low, high = np.log(low), np.log(high)
            half_range = (high - low) / 2
            return (high + low) / 2, np.where(half_range > 0, half_range, np.inf)
        raise ValueError(f"unknown scaler {name!r}; valid: {', '.join(NAMES)}")

    @staticmethod
    def _like(values: np.ndarray, x):
        if isinstance(x, torch.Tensor):
            return torch.as_tensor(values, dtype=x.dtype if x.is_floating_point() else torch.float32, device=x.device)
        return values.astype(x.dtype if np.issubdtype(np.asarray(x).dtype, np.floating) else np.float64)

    def _logged(self, name: str) -> bool:
        return name == "structure" and bool(self.structure_log)

    def normalize(self, name: str, x):
        """Physical units -> [-1, 1] (on the training split); same type, dtype and device as ``x``."""
        offset, scale = self._affine(name)
        if self._logged(name):
            x = x.log() if isinstance(x, torch.Tensor) else np.log(x)
        return (x - self._like(offset, x)) / self._like(scale, x)

    def denormalize(self, name: str, x):
        """Inverse of `normalize`; a degenerate structure column returns its single value."""
        offset, scale = self._affine(name)
        finite_scale = np.where(np.isfinite(scale), scale, 0.0)
        y = x * self._like(finite_scale, x) + self._like(offset, x)
        if self._logged(name):
            return y.exp() if isinstance(y, torch.Tensor) else np.exp(y)
        return y
