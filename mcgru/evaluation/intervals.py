"""Prediction intervals: bands calibrated on the validation structures, and the out-of-range score.

Split conformal prediction (Vovk et al. 2005; Lei et al. 2018, "Distribution-free predictive
inference for regression"): the validation structures, never trained on, give residual scores;
the ⌈(n + 1) L⌉-th smallest of n scores bounds a new one with probability at least L when the
new sample is exchangeable with them. Three bands are calibrated, each per response:

- **step**: |y(t) - ŷ(t)| ≤ q · scale(t), at every valid step. Method ``split``: scale 1, one
  width per response. Method ``scaled`` (normalised conformal, Papadopoulos et al. 2008): scale =
  the envelope of the prediction (the largest |ŷ| within ``window`` steps around t) plus a floor,
  so the band widens where the response is large and narrows in the free vibration.
- **peak**: |log(peak / peak̂)| ≤ q of the largest |response| over the valid steps.
- **peak drift**: the same of the largest |drift| (cases that declare drifts); the empirical
  distribution of its log-ratios gives the probability of passing the truncation drift.

Every scale is multiplied by ``max(1, novelty)``, the out-of-range score of the prediction
(`novelty`): the distance of its normalised features and PGA to the nearest training structure,
in units of the training structures' own typical nearest-neighbour distance (1: as far as
training structures are from each other). Calibrated with that factor, the band keeps its
coverage on structures like the validation ones and widens beyond them.

A `Calibration` is plain data (lists and floats): it travels in a run's exported checkpoint and
gives a band at any level, its scores kept as quantiles.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
from scipy.ndimage import maximum_filter1d

from mcgru.config import INTERVAL_METHODS

LEVEL = 0.9
"""The default nominal level of a band."""
QUANTILES = 2001
"""How many quantiles of each score distribution a `Calibration` keeps."""
WINDOW_S = 1.0
"""The ``scaled`` method's envelope window (s), centred on each step."""
FLOOR = 0.1
"""The ``scaled`` method's floor, as a fraction of each response's RMS on the validation set."""


def check_level(level) -> float:
    """``level`` as a float in (0, 1), else ValueError in one line."""
    if isinstance(level, bool) or not isinstance(level, (int, float)) or not 0 < level < 1:
        raise ValueError(f"level = {level!r} is not valid: a band's nominal level lies in (0, 1), e.g. 0.9")
    return float(level)


def suffix(level: float) -> str:
    """The metric suffix of a level: 0.9 -> ``90``, 0.95 -> ``95``, 0.975 -> ``97.5``."""
    return f"{round(check_level(level) * 100, 4):g}"


def conformal_rank(n: int, level: float) -> float:
    """The quantile (in [0, 1]) of n scores that split conformal takes: ⌈(n + 1) L⌉ / n (1: the largest)."""
    return min(1.0, math.ceil((n + 1) * level) / n) if n else 1.0


def _quantiles(scores: np.ndarray) -> list[float]:
    """`QUANTILES` evenly spaced quantiles (the 0th to the 100th percentile) of ``scores``."""
    scores = np.asarray(scores, dtype=np.float64).ravel()
    scores = scores[np.isfinite(scores)]
    return np.quantile(scores, np.linspace(0, 1, QUANTILES), method="higher").tolist() if len(scores) else []


@dataclasses.dataclass
class Calibration:
    """What a band needs, from the validation set: each score distribution as `QUANTILES`
    quantiles and its count, and the training structures for the out-of-range score.

    Attributes:
        method: one of `mcgru.config.INTERVAL_METHODS`.
        level: the nominal level the run was calibrated and scored at.
        window: the ``scaled`` envelope window (steps).
        floor: [R] the ``scaled`` scale's floor (the responses' units).
        step: [R] quantiles of the step scores; step_count: their count.
        peak: [R] quantiles of |log peak ratio|; peak_count.
        drift: quantiles of the signed log ratio (true / predicted) of the peak drift, [] without
            drifts; drift_count.
        train_points: [S, F + I + 1] the training structures' normalised features, their inputs
            scaled to [-1, 1] over `input_ranges`, and 0 for the PGA.
        input_ranges: [I] the training structures' [min, max] of each simulator input.
        pga_range: [min, max] of the training PGAs (g).
        reference: the training structures' median nearest-neighbour distance (normalised units).
    """

    method: str
    level: float
    window: int
    floor: list[float]
    step: list[list[float]]
    step_count: int
    peak: list[list[float]]
    peak_count: int
    drift: list[float]
    drift_count: int
    train_points: list[list[float]]
    input_ranges: list[list[float]]
    pga_range: list[float]
    reference: float

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, content: dict) -> Calibration:
        fields = {f.name for f in dataclasses.fields(cls)}
        return cls(**{key: content[key] for key in fields})

    def quantile(self, kind: str, level: float | None = None) -> np.ndarray:
        """The conformal bound of ``kind`` ("step" [R], "peak" [R], "drift": |log ratio|) at ``level``."""
        level = self.level if level is None else check_level(level)
        if kind == "drift":
            values, count = np.abs(np.asarray(self.drift)), self.drift_count
            return np.quantile(values, conformal_rank(count, level), method="higher") if len(values) else np.inf
        values, count = np.asarray(getattr(self, kind)), getattr(self, f"{kind}_count")
        rank = conformal_rank(count, level)
        return np.array([np.quantile(row, rank, method="higher") if len(row) else np.inf for row in values])

    def novelty(self, features: np.ndarray, pga: np.ndarray, inputs: np.ndarray | None = None) -> np.ndarray:
        """[N] out-of-range score of structures with normalised features [N, F] and simulator
        inputs [N, I] (their units; None or NaN where unknown: the features alone count) under
        PGAs [N] (g): the distance to the nearest training structure, the inputs scaled to
        [-1, 1] over the training inputs and the PGA counted by how far it lies outside the
        training PGAs (in units of their span), over `reference`."""
        points = np.asarray(self.train_points)
        low, high = self.pga_range
        pga = np.asarray(pga, np.float64)
        outside = np.maximum(0, np.maximum(low - pga, pga - high)) / max(high - low, 1e-12)
        scaled = (np.full((len(pga), len(self.input_ranges)), np.nan) if inputs is None or not self.input_ranges
                  else _scaled(np.asarray(inputs, np.float64), self.input_ranges))
        query = np.concatenate([np.asarray(features, np.float64), scaled, outside[:, None]], axis=1)
        squares = np.nan_to_num((query[:, None, :] - points[None]) ** 2)  # an unknown input counts 0
        return np.sqrt(squares.sum(-1)).min(axis=1) / self.reference

    def scale(self, prediction: np.ndarray, novelty: np.ndarray) -> np.ndarray:
        """[N, T, R] the step band's scale of predictions [N, T, R] with out-of-range scores [N]."""
        widening = np.maximum(1.0, novelty)[:, None, None]
        if self.method == "split":
            return np.broadcast_to(widening, prediction.shape)
        return (envelope(prediction, self.window) + np.asarray(self.floor)) * widening

    def band(self, prediction: np.ndarray, novelty: np.ndarray, level: float | None = None):
        """(lower, upper) [N, T, R] of predictions [N, T, R] at ``level`` (default: the run's)."""
        half = self.quantile("step", level) * self.scale(prediction, novelty)
        return prediction - half, prediction + half

    def peak_band(self, peak: np.ndarray, novelty: np.ndarray, level: float | None = None, kind: str = "peak"):
        """(lower, upper) of predicted peaks [N, R] ("peak") or [N] ("drift": the peak drift)."""
        bound, widening = self.quantile(kind, level), np.maximum(1.0, novelty)  # [R] or a scalar; [N]
        factor = np.outer(widening, bound) if np.ndim(peak) == 2 else widening * bound
        with np.errstate(over="ignore"):  # an unbounded band (too few validation samples) is [0, inf]
            return peak * np.exp(-factor), peak * np.exp(factor)

    def exceedance_probability(self, peak_drift: np.ndarray, threshold: float, novelty: np.ndarray) -> np.ndarray:
        """[N] probability that the true peak drift passes ``threshold``, from predicted peak
        drifts [N]: the share of the validation log-ratios (widened as the band) that carry
        the prediction past it."""
        if not self.drift_count:
            return np.full(len(peak_drift), np.nan)
        ratios = np.asarray(self.drift)[None, :] * np.maximum(1.0, novelty)[:, None]
        with np.errstate(over="ignore"):
            return (np.asarray(peak_drift)[:, None] * np.exp(ratios) > threshold).mean(axis=1)


def envelope(prediction: np.ndarray, window: int) -> np.ndarray:
    """[N, T, R] the largest |prediction| within ``window`` steps centred on each step."""
    return maximum_filter1d(np.abs(prediction), size=max(1, int(window)), axis=1, mode="nearest")


def peaks(values: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """[N, R] the largest |value| of [N, T, R] over the valid steps ``valid`` [N, T]."""
    return np.where(valid[..., None], np.abs(values), 0.0).max(axis=1)


def _log_ratio(true, predicted) -> np.ndarray:
    tiny = 1e-12
    return np.log(np.maximum(true, tiny) / np.maximum(predicted, tiny))


def _scaled(values: np.ndarray, ranges) -> np.ndarray:
    """Values [N, I] min-max scaled to [-1, 1] over ``ranges`` [I] of [min, max] (a constant input: 0)."""
    low, high = np.asarray(ranges, np.float64).T.reshape(2, -1)
    return 2 * (values - low) / np.where(high > low, high - low, 1.0) - 1 if len(low) else values


def reference_distance(points: np.ndarray) -> float:
    """The median distance of each of ``points`` [S, D] to its nearest other one (1 for one point)."""
    if len(points) < 2:
        return 1.0
    distance = np.sqrt(((points[:, None, :] - points[None]) ** 2).sum(-1))
    np.fill_diagonal(distance, np.inf)
    return float(np.median(distance.min(axis=1))) or 1.0


def calibrate(validation, train_features: np.ndarray, pga_range, *, dt: float, method: str = INTERVAL_METHODS[0],
              level: float = LEVEL, train_inputs: np.ndarray | None = None) -> Calibration:
    """A `Calibration` from the `mcgru.evaluation.Evaluation` of the validation split.

    Args:
        validation: its predictions, targets, normalised features and PGAs.
        train_features: [S, F] the training structures' normalised features.
        pga_range: [min, max] of the training PGAs (g).
        dt: the step (s), for the envelope window.
        method: the step band's (`mcgru.config.INTERVAL_METHODS`).
        level: the nominal level the run is scored at.
        train_inputs: [S, I] the training structures' simulator inputs (None: the features alone).
    """
    if method not in INTERVAL_METHODS:
        raise ValueError(f"interval method {method!r} is not valid; valid: {', '.join(INTERVAL_METHODS)}")
    train_inputs = np.zeros((len(train_features), 0)) if train_inputs is None else np.asarray(train_inputs, np.float64)
    input_ranges = [[float(train_inputs[:, i].min()), float(train_inputs[:, i].max())]
                    for i in range(train_inputs.shape[1])]
    train_points = np.concatenate([np.asarray(train_features, np.float64), _scaled(train_inputs, input_ranges),
                                   np.zeros((len(train_features), 1))], 1)
    valid = np.isfinite(validation.target)  # [N, T, R]
    rms = np.sqrt(np.nanmean(validation.target ** 2, axis=(0, 1)))
    calibration = Calibration(method=method, level=check_level(level), window=max(1, round(WINDOW_S / dt)),
                              floor=(FLOOR * rms).tolist(), step=[], step_count=0, peak=[], peak_count=0,
                              drift=[], drift_count=0, train_points=train_points.tolist(), input_ranges=input_ranges,
                              pga_range=[float(v) for v in pga_range], reference=reference_distance(train_points))
    inputs = validation.inputs if train_inputs.shape[1] else None
    novelty = calibration.novelty(validation.features, validation.pga, inputs)
    widening = np.maximum(1.0, novelty)
    scores = np.abs(validation.target - validation.prediction) / calibration.scale(validation.prediction, novelty)
    calibration.step = [_quantiles(scores[..., r][valid[..., r]]) for r in range(scores.shape[-1])]
    calibration.step_count = int(valid[..., 0].sum())
    steps = valid[..., 0]
    ratio = np.abs(_log_ratio(peaks(validation.target, steps), peaks(validation.prediction, steps)))
    calibration.peak = [_quantiles(ratio[:, r] / widening) for r in range(ratio.shape[1])]
    calibration.peak_count = len(ratio)
    if validation.signature.drifts:
        drift = _log_ratio(*peak_drifts(validation)) / widening
        calibration.drift, calibration.drift_count = _quantiles(drift), len(drift)
    return calibration


def peak_drifts(evaluation) -> tuple[np.ndarray, np.ndarray]:
    """([N] true, [N] predicted) largest |drift| of each sample of an `Evaluation` over its valid steps."""
    lengths = {d.length: evaluation.drift_length[:, i] for i, d in enumerate(evaluation.signature.drifts)}
    true = np.abs(evaluation.signature.drift_histories(np.nan_to_num(evaluation.target), lengths))
    predicted = np.abs(evaluation.signature.drift_histories(evaluation.prediction, lengths))
    steps = np.isfinite(evaluation.target[..., 0])[..., None]
    true = np.where(steps, true, 0).max(axis=(1, 2))
    predicted = np.where(steps, predicted, 0).max(axis=(1, 2))
    return true, predicted
