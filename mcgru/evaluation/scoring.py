"""Scoring a trained surrogate: every test sample exactly once, through a one-device Trainer.

`evaluate` runs `SurrogateModule.test_step` under a Lightning Trainer on one device (no
DistributedSampler, which pads and duplicates samples under DDP), also after a DDP fit; the
module collects an `Evaluation`: the predictions in their units, one row per sample, and their scores.
`predict` runs `predict_step` on structures (their features) and records given in physical units
(unchecked: `mcgru.prediction` checks them against the training ranges).
"""

from __future__ import annotations

import dataclasses
import functools

import lightning.pytorch as pl
import numpy as np
import torch

from mcgru.config import INTERVAL_METHODS
from mcgru.evaluation.intervals import LEVEL, Calibration, calibrate, peak_drifts, peaks, suffix
from mcgru.evaluation.metrics import exceedance_scores, masked_pearson, r2_score, response_key
from mcgru.simulate import Signature


@dataclasses.dataclass
class Evaluation:
    """Predictions of a whole test set in the responses' units, one row per sample.

    Attributes:
        metrics: `<prefix>/mse` (unit², m² for displacements), `<prefix>/mae` (unit),
            `<prefix>/r2` pooled over the valid steps of all samples and responses (with several
            responses also per response, `mcgru.evaluation.metrics.response_key`), `<prefix>/ci_mean`,
            `<prefix>/ci_median` (the paper's correlation index CI, Pearson per sample over its
            valid steps, section 3.2), `<prefix>/n_samples`; where the case has a truncation drift
            also the exceedance flagging of `mcgru.evaluation.metrics.exceedance_scores`
            (`<prefix>/exceed_precision`, `..._recall`, `..._tp`, `..._fp`, `..._fn`, `..._tn`).
        prediction: [N, T, R] predicted responses, every step.
        target: [N, T, R] simulated responses, NaN after each sample's valid steps.
        valid_steps: [N] valid leading steps of each sample (T for SDOF cases).
        drift_length: [N, D] the length input of each of the simulator's drifts.
        truncation_drift: [N] the drift ratio past which a history is truncated, inf where the
            case has no truncation drift.
        status: [N] outcome codes (`mcgru.data.cache.STATUS`).
        ci: [N] correlation index of each sample.
        structure_id, record_id: [N] int; pga: [N] (g).
        signature: the names and units of the responses (`mcgru.simulate.Signature`).
        features: [N, F] the structure's features as the network takes them (normalised).
        inputs: [N, I] the structure's simulator inputs (`signature.inputs`, their units).
        calibration: the `mcgru.evaluation.intervals.Calibration` of the bands, once `calibrate` ran;
        lower, upper: [N, T, R] its band of every step; novelty: [N] the out-of-range score.
    """

    metrics: dict[str, float]
    prediction: np.ndarray
    target: np.ndarray
    valid_steps: np.ndarray
    drift_length: np.ndarray
    truncation_drift: np.ndarray
    status: np.ndarray
    ci: np.ndarray
    structure_id: np.ndarray
    record_id: np.ndarray
    pga: np.ndarray
    signature: Signature
    features: np.ndarray | None = None
    inputs: np.ndarray | None = None
    calibration: Calibration | None = None
    level: float | None = None
    lower: np.ndarray | None = None
    upper: np.ndarray | None = None
    novelty: np.ndarray | None = None

    @classmethod
    def from_batches(cls, parts: list[dict[str, np.ndarray]], scores: dict[str, float], prefix: str,
                     signature: Signature) -> Evaluation:
        """Concatenate per-batch arrays (the fields but ``metrics`` and ``signature``) and
        complete the scores (``scores``: the pooled MSE / MAE / R²) with those of each response
        (several responses only), CI, the sample count and exceedance."""
        if not parts:
            raise ValueError("the test dataloader yielded no samples")
        arrays = {key: np.concatenate([part[key] for part in parts]) for key in parts[0]}
        scores = {**scores, f"{prefix}/ci_mean": float(np.nanmean(arrays["ci"])),
                  f"{prefix}/ci_median": float(np.nanmedian(arrays["ci"])),
                  f"{prefix}/n_samples": float(len(arrays["ci"]))}
        evaluation = cls(metrics=scores, signature=signature, **arrays)
        if len(signature.responses) > 1:
            scores.update(evaluation.response_scores(prefix))
        if evaluation.truncates:
            scores.update(exceedance_scores(evaluation.exceeded, evaluation.predicted_exceeded, prefix))
        return evaluation

    def response_ci(self, response: int) -> np.ndarray:
        """[N] correlation index of one response of each sample over its valid steps (CI of
        that response alone; `ci` takes every response of a sample together)."""
        target = torch.from_numpy(self.target[..., response:response + 1])  # [N, T, 1]
        prediction = torch.from_numpy(self.prediction[..., response:response + 1])
        valid = torch.isfinite(target)
        return masked_pearson(prediction, target.nan_to_num(), valid).numpy()

    def response_scores(self, prefix: str) -> dict[str, float]:
        """MSE, MAE, R² and the CI's mean of each response over the valid steps:
        `<prefix>/<response>/<name>`."""
        scores = {}
        for r, name in enumerate(self.signature.response_names):
            target = self.target[..., r]
            valid = np.isfinite(target)
            prediction, target = (torch.from_numpy(a[valid]).double() for a in (self.prediction[..., r], target))
            error = prediction - target
            scores |= {response_key(prefix, name, "mse"): float(error.square().mean()),
                       response_key(prefix, name, "mae"): float(error.abs().mean()),
                       response_key(prefix, name, "r2"): float(r2_score(prediction, target)),
                       response_key(prefix, name, "ci_mean"): float(np.nanmean(self.response_ci(r)))}
        return scores

    def calibrate(self, calibration: Calibration, prefix: str, level: float | None = None) -> dict[str, float]:
        """Set the bands of ``calibration`` at ``level`` (default: its own) and add their scores
        to `metrics` (`band_scores`); those scores."""
        self.calibration, self.level = calibration, calibration.level if level is None else level
        self.novelty = calibration.novelty(self.features, self.pga, self.inputs)
        self.lower, self.upper = calibration.band(self.prediction, self.novelty, self.level)
        scores = self.band_scores(prefix, np.ones(len(self.pga), dtype=bool))
        self.metrics.update(scores)
        return scores

    def band_scores(self, prefix: str, samples: np.ndarray) -> dict[str, float]:
        """The bands' scores over ``samples`` [N] bool, keys ``<prefix>/<name>_<level>``:
        coverage (share of valid steps inside the step band), peak_coverage (share of samples
        whose peak lies in its peak band), width (mean width of the step band, the responses'
        unit), relative_width (width over the RMS of the simulated responses), per response where
        there are several; with drifts drift_coverage (the peak drift
        band's) and band_exceed_* (exceedance flagged where the drift band's upper bound passes
        the truncation drift); novelty_mean (the out-of-range score)."""
        level, tag = self.level, suffix(self.level)
        valid = np.isfinite(self.target[samples])  # [n, T, R]
        target, lower, upper = self.target[samples], self.lower[samples], self.upper[samples]
        inside = (lower <= target) & (target <= upper)
        steps = valid[..., 0]
        peak = peaks(self.target[samples], steps)
        low, high = self.calibration.peak_band(peaks(self.prediction[samples], steps), self.novelty[samples], level)
        in_peak = (low <= peak) & (peak <= high)  # [n, R]
        width = upper - lower
        scores = {f"{prefix}/coverage_{tag}": float(inside[valid].mean()),
                  f"{prefix}/peak_coverage_{tag}": float(in_peak.mean()),
                  f"{prefix}/width_{tag}": float(width[valid].mean()),
                  f"{prefix}/relative_width_{tag}": float(width[valid].mean() / np.sqrt(np.mean(target[valid] ** 2))),
                  f"{prefix}/novelty_mean": float(self.novelty[samples].mean())}
        if len(self.signature.responses) > 1:
            for r, name in enumerate(self.signature.response_names):
                scores |= {response_key(prefix, name, f"coverage_{tag}"): float(inside[..., r][valid[..., r]].mean()),
                           response_key(prefix, name, f"peak_coverage_{tag}"): float(in_peak[:, r].mean()),
                           response_key(prefix, name, f"width_{tag}"): float(width[..., r][valid[..., r]].mean())}
        if self.signature.drifts:
            true, predicted = (values[samples] for values in self.valid_peak_drifts)
            low, high = self.calibration.peak_band(predicted, self.novelty[samples], level, kind="drift")
            scores[f"{prefix}/drift_coverage_{tag}"] = float(((low <= true) & (true <= high)).mean())
        if self.truncates:
            scores |= {key.replace("/exceed_", f"/band{tag}_exceed_"): value for key, value in exceedance_scores(
                self.exceeded[samples], self.band_exceeded[samples], prefix).items()}
        return scores

    @property
    def band_exceeded(self) -> np.ndarray:
        """[N] bool: the upper bound of the peak-drift band (on the prediction's every step)
        passes the truncation drift: an exceedance flagged so that a likely one is not missed."""
        _, high = self.calibration.peak_band(self.predicted_peak_drift, self.novelty, self.level, kind="drift")
        return high > self.truncation_drift

    @functools.cached_property
    def valid_peak_drifts(self) -> tuple[np.ndarray, np.ndarray]:
        """([N] simulated, [N] predicted) largest |drift| of each sample over its valid steps
        (`mcgru.evaluation.intervals.peak_drifts`), once for every subset scored."""
        return peak_drifts(self)

    @functools.cached_property
    def predicted_peak_drift(self) -> np.ndarray:
        """[N] the largest predicted |drift| of each sample over every step (0 without drifts)."""
        lengths = {drift.length: self.drift_length[:, i] for i, drift in enumerate(self.signature.drifts)}
        return np.abs(self.signature.drift_histories(self.prediction, lengths)).max(axis=(1, 2), initial=0.0)

    @property
    def truncates(self) -> bool:
        """The case truncates its histories at a drift (so exceedance is scored)."""
        return bool(np.isfinite(self.truncation_drift).any())

    @property
    def exceeded(self) -> np.ndarray:
        """[N] bool: the simulated drift passed the truncation drift (collapses included)."""
        return self.valid_steps < self.target.shape[1]

    @property
    def predicted_exceeded(self) -> np.ndarray:
        """[N] bool: the largest predicted |drift| passes the truncation drift at some step."""
        return self.predicted_peak_drift > self.truncation_drift


def _one_device_trainer(accelerator: str) -> pl.Trainer:
    return pl.Trainer(accelerator=accelerator, devices=1, logger=False, enable_checkpointing=False,
                      enable_progress_bar=False, enable_model_summary=False)


def evaluate(module, data, *, prefix: str = "test", accelerator: str = "auto", bands: bool = True) -> Evaluation:
    """Score ``module`` (a `SurrogateModule`) on ``data`` (a datamodule: its test split; or
    test batches), every sample once; with the bands of the module's calibration (if it has one).

    Args:
        module: the trained `SurrogateModule`; its `evaluation` is filled and returned.
        data: a `LightningDataModule` (its test split is scored), or the test batches (dataloaders of
            `Trainer.test`).
        prefix: metric key prefix ("test", or e.g. "nearfield").
        accelerator: Lightning's accelerator of the one device ("auto": a GPU when there is one).
        bands: score the bands of ``module.calibration`` too (`Evaluation.calibrate`).
    """
    module.test_prefix = prefix
    where = {"datamodule": data} if isinstance(data, pl.LightningDataModule) else {"dataloaders": data}
    _one_device_trainer(accelerator).test(module, verbose=False, **where)
    if bands and getattr(module, "calibration", None) is not None:
        module.evaluation.calibrate(module.calibration, prefix)
    return module.evaluation


def calibrate_on_validation(module, dm, *, level: float = LEVEL, method: str = INTERVAL_METHODS[0],
                            accelerator: str = "auto") -> Calibration:
    """The `Calibration` of ``module``'s bands from its predictions of ``dm``'s validation split
    (a `CaseDataModule`, set up here), with its training structures for the out-of-range score."""
    dm.prepare_data()
    dm.setup()
    validation = evaluate(module, [dm.val_dataloader()], prefix="val", accelerator=accelerator, bands=False)
    features, inputs, pga_range = training_structures(dm)
    return calibrate(validation, features, pga_range, dt=dm.dt, method=method, level=level, train_inputs=inputs)


def training_structures(dm) -> tuple[np.ndarray, np.ndarray, list[float]]:
    """What the out-of-range score measures against, from a set-up `CaseDataModule`: the training
    structures' normalised features [S, F] and simulator inputs [S, I], and [min, max] of the
    training PGAs (g)."""
    train = dm.dataset("train")
    pgas, used = train.pga_g[np.unique(train.cells[:, 2])], np.unique(train.cells[:, 0])
    return train.structures[used], train.inputs[used], [float(pgas.min()), float(pgas.max())]


def predict(module, ground_acceleration: np.ndarray, structure: np.ndarray, *, accelerator: str = "auto",
            batch_size: int = 256) -> np.ndarray:
    """Responses [n, T, R] (in their units) of structures given by their features [n, F] (the
    module's `signature`, e.g. mass kg and stiffness N/m) under ground accelerations [n, T]
    (m/s², prepared at dt 0.02 s), by ``module``'s `predict_step`, batch by batch on one device
    ("auto": a GPU when there is one). Unchecked: `mcgru.prediction.Predictor` checks the
    structures and PGAs against the training ranges first."""
    cuda = accelerator in ("gpu", "cuda") or (accelerator == "auto" and torch.cuda.is_available())
    module = module.to("cuda" if cuda else "cpu").eval()
    ground = torch.as_tensor(np.asarray(ground_acceleration, dtype=np.float32))[..., None]  # [n, T, 1]
    structures = torch.as_tensor(np.asarray(structure, dtype=np.float32))  # [n, F]
    with torch.inference_mode():
        batches = [module.predict_step((g.to(module.device), s.to(module.device)), i)
                   for i, (g, s) in enumerate(zip(ground.split(batch_size), structures.split(batch_size)))]
    return torch.cat(batches).numpy()
