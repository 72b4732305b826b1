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
are scaled with the training statistics, never refitted. `Scalers.state_dict` gives plain
float64 tensors that a checkpoint stores (torch >= 2.6 loads them with ``weights_only=True``).
"""

from __future__ import annotations

import numpy as np
import torch

NAMES = ("ground_motion", "structure", "response")
STRUCTURE_SCALINGS = ("linear", "log")


class Scalers:
    """Invertible [-1, 1] scalings of `NAMES`; works on torch tensors and numpy arrays alike."""

    _STATE_KEYS = ("ground_motion_scale", "response_scale", "structure_min", "structure_max")

    def __init__(self, ground_motion_scale: float, response_scale: float, structure_min, structure_max,
                 structure_log: bool = False):
        self.ground_motion_scale = float(ground_motion_scale)
        self.response_scale = float(response_scale)
        self.structure_min = np.asarray(structure_min, dtype=np.float64).reshape(-1)
        self.structure_max = np.asarray(structure_max, dtype=np.float64).reshape(-1)
        self.structure_log = bool(structure_log)
        if self.structure_log and np.any(self.structure_min <= 0):
            raise ValueError("structure_log needs structures > 0")
        for name, value in (("ground_motion_scale", self.ground_motion_scale), ("response_scale", self.response_scale)):
            if not (np.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be finite and > 0, got {value!r}")
        if self.structure_min.shape != self.structure_max.shape or np.any(self.structure_max < self.structure_min):
            raise ValueError("structure_min and structure_max must have one shape and min <= max")

    @classmethod
    def fit(cls, ground_motion_peaks, structures, responses, structure_log: bool = False) -> Scalers:
        """Fit on training data.

        Args:
            ground_motion_peaks: [N] max |ground acceleration| (m/s²) of each training sample.
            structures: [n_s, 2] (mass kg, stiffness N/m) of the training structures.
            responses: [N, T] training displacements (m), NaN on invalid steps.
            structure_log: map log(mass), log(stiffness) instead of mass, stiffness.
        """
        return cls(
            np.max(np.abs(ground_motion_peaks)),
            np.nanmax(np.abs(responses)),
            np.min(structures, axis=0),
            np.max(structures, axis=0),
            structure_log,
        )

    def state_dict(self) -> dict[str, torch.Tensor]:
        return {
            "ground_motion_scale": torch.tensor(self.ground_motion_scale, dtype=torch.float64),
            "response_scale": torch.tensor(self.response_scale, dtype=torch.float64),
            "structure_min": torch.tensor(self.structure_min, dtype=torch.float64),
            "structure_max": torch.tensor(self.structure_max, dtype=torch.float64),
            "structure_log": torch.tensor(self.structure_log),
        }

    @classmethod
    def from_state(cls, state: dict) -> Scalers:
        """Rebuild from `state_dict` output (tensors, arrays or floats)."""
        def plain(key):
            if key not in state:
                raise ValueError(f"scaler state lacks {key!r}; it needs {', '.join(cls._STATE_KEYS)}")
            value = state[key]
            return value.detach().cpu().double().numpy() if isinstance(value, torch.Tensor) else np.asarray(value, float)

        return cls(*(plain(key) for key in cls._STATE_KEYS), structure_log=bool(state.get("structure_log", False)))

    def _affine(self, name: str):
        """(offset, scale) with normalized = (x - offset) / scale; a degenerate column has scale inf."""
        if name == "ground_motion":
            return np.zeros(1), np.array([self.ground_motion_scale])
        if name == "response":
            return np.zeros(1), np.array([self.response_scale])
        if name == "structure":
            low, high = self.structure_min, self.structure_max
            if self.structure_log:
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
        return name == "structure" and self.structure_log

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
