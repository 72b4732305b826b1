"""Normalisation of the network's inputs and outputs to [-1, 1], fitted on the training split only.

* ``ground_motion``: x / s with s = max |x| over the training samples (sign-preserving, 0 stays 0).
* ``response`` [.., R]: the same per response, each by its own max |x| (responses of different
  units or sizes each fill [-1, 1]).
* ``structure`` [.., F] (the simulator's features): per feature 2 (x - min) / (max - min) - 1
  over the training structures; a feature with a single value (one training structure, the
  fixed-structure baselines) maps to 0 and back to that value. A feature declared with log
  scaling (`mcgru.simulate.Feature`) is mapped the same way in log(x): for the column, whose
  stiffness spans 16-336 MN/m (k ∝ 1/H³), a linear map puts the flexible columns, which respond
  most, within 5 % of -1; in log coordinates they spread evenly, and the natural frequency
  log ω = (log k − log m) / 2 is a linear function of the inputs.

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


class Scalers(nn.Module):
    """Invertible [-1, 1] scalings of `NAMES`, on torch tensors and numpy arrays alike.

    An `nn.Module` whose state is five buffers: ``ground_motion_scale`` [] and ``response_scale``
    [R] float64, ``structure_min`` [F], ``structure_max`` [F] float64 and ``structure_log`` [F]
    bool, so it travels in the state dict of the module that holds it
    (`mcgru.surrogate.module.SurrogateModule`) and in any checkpoint of it.
    ``Scalers(structure_size=F, response_size=R)`` is the identity, to be filled by
    `load_state_dict` or `copy_`.
    """

    def __init__(self, ground_motion_scale: float = 1.0, response_scale=None, structure_min=None,
                 structure_max=None, structure_log=None, *, structure_size: int = 1, response_size: int = 1):
        super().__init__()
        response = np.ones(response_size) if response_scale is None else np.asarray(response_scale, np.float64)
        response = response.reshape(-1)
        if not (np.isfinite(ground_motion_scale) and ground_motion_scale > 0):
            raise ValueError(f"ground_motion_scale must be finite and > 0, got {ground_motion_scale!r}")
        if not np.all(np.isfinite(response) & (response > 0)):
            raise ValueError(f"response_scale must be finite and > 0, got {response!r}")
        low = np.full(structure_size, -1.0) if structure_min is None else np.asarray(structure_min, np.float64)
        high = np.ones(structure_size) if structure_max is None else np.asarray(structure_max, np.float64)
        low, high = low.reshape(-1), high.reshape(-1)
        logged = np.zeros(low.shape, bool) if structure_log is None else np.broadcast_to(
            np.asarray(structure_log, bool), low.shape)
        if low.shape != high.shape or np.any(high < low):
            raise ValueError("structure_min and structure_max must have one shape and min <= max")
        if np.any(low[logged] <= 0):
            raise ValueError("a log-scaled feature needs values > 0")
        self.register_buffer("ground_motion_scale", torch.tensor(float(ground_motion_scale), dtype=torch.float64))
        self.register_buffer("response_scale", torch.tensor(response, dtype=torch.float64))
        self.register_buffer("structure_min", torch.tensor(low, dtype=torch.float64))
        self.register_buffer("structure_max", torch.tensor(high, dtype=torch.float64))
        self.register_buffer("structure_log", torch.tensor(np.array(logged)))

    @classmethod
    def fit(cls, ground_motion_peaks, structures, responses, structure_log=False) -> Scalers:
        """Fit on training data.

        Args:
            ground_motion_peaks: [N] max |ground acceleration| (m/s²) of each training sample.
            structures: [n_s, F] features of the training structures.
            responses: [N, T, R] training responses, NaN on invalid steps.
            structure_log: [F] (or one for all) map log(feature) instead of the feature.
        """
        return cls(np.max(np.abs(ground_motion_peaks)), np.nanmax(np.abs(responses), axis=(0, 1)),
                   np.min(structures, axis=0), np.max(structures, axis=0), structure_log)

    @classmethod
    def from_state(cls, state: dict) -> Scalers:
        """Rebuild from a `state_dict` (tensors, arrays or floats)."""
        def plain(key):
            if key not in state:
                raise ValueError(f"scaler state lacks {key!r}; it needs ground_motion_scale, response_scale, "
                                 "structure_min, structure_max, structure_log")
            value = state[key]
            return value.detach().cpu().numpy() if isinstance(value, torch.Tensor) else np.asarray(value)

        return cls(float(plain("ground_motion_scale")), plain("response_scale").astype(np.float64),
                   plain("structure_min").astype(np.float64), plain("structure_max").astype(np.float64),
                   plain("structure_log").astype(bool))

    def _affine(self, name: str):
        """(offset, scale) float64 arrays with normalized = (x - offset) / scale; a degenerate
        structure column has scale inf."""
        if name == "ground_motion":
            return np.zeros(1), np.array([float(self.ground_motion_scale)])
        if name == "response":
            scale = self.response_scale.cpu().numpy()
            return np.zeros_like(scale), scale
        if name == "structure":
            low, high = self.structure_min.cpu().numpy(), self.structure_max.cpu().numpy()
            logged = self.structure_log.cpu().numpy()
            low, high = np.where(logged, np.log(np.where(logged, low, 1.0)), low), np.where(
                logged, np.log(np.where(logged, high, 1.0)), high)
            half_range = (high - low) / 2
            return (high + low) / 2, np.where(half_range > 0, half_range, np.inf)
        raise ValueError(f"unknown scaler {name!r}; valid: {', '.join(NAMES)}")

    @staticmethod
    def _like(values: np.ndarray, x):
        if isinstance(x, torch.Tensor):
            return torch.as_tensor(values, dtype=x.dtype if x.is_floating_point() else torch.float32, device=x.device)
        return values.astype(x.dtype if np.issubdtype(np.asarray(x).dtype, np.floating) else np.float64)

    def _logged(self, x, inverse: bool = False):
        """``x`` [.., F] with the log-scaled features replaced by their logs (``inverse``: exps)."""
        logged = self.structure_log.cpu().numpy()
        if not logged.any():
            return x
        if isinstance(x, torch.Tensor):
            mapped = x.exp() if inverse else x.log()
            return mapped if logged.all() else torch.where(torch.as_tensor(logged, device=x.device), mapped, x)
        with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
            mapped = np.exp(x) if inverse else np.log(x)
        return mapped if logged.all() else np.where(logged, mapped, x)

    def normalize(self, name: str, x):
        """Physical units -> [-1, 1] (on the training split); same type, dtype and device as ``x``."""
        offset, scale = self._affine(name)
        if name == "structure":
            x = self._logged(x)
        return (x - self._like(offset, x)) / self._like(scale, x)

    def denormalize(self, name: str, x):
        """Inverse of `normalize`; a degenerate structure column returns its single value."""
        offset, scale = self._affine(name)
        finite_scale = np.where(np.isfinite(scale), scale, 0.0)
        y = x * self._like(finite_scale, x) + self._like(offset, x)
        return self._logged(y, inverse=True) if name == "structure" else y
