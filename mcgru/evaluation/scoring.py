"""Scoring a trained surrogate: every test sample exactly once, through a one-device Trainer.

`evaluate` runs `SurrogateModule.test_step` under a Lightning Trainer on one device (no
DistributedSampler, which pads and duplicates samples under DDP), also after a DDP fit; the
module collects an `Evaluation`: the predictions in their units, one row per sample, and their scores.
`predict` runs `predict_step` on structures (their features) and records given in physical units
(unchecked: `mcgru.prediction` checks them against the training ranges).
"""

from __future__ import annotations

import dataclasses

import lightning.pytorch as pl
import numpy as np
import torch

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
        lengths = {drift.length: self.drift_length[:, i] for i, drift in enumerate(self.signature.drifts)}
        peak = np.abs(self.signature.drift_histories(self.prediction, lengths)).max(axis=(1, 2), initial=0.0)
        return peak > self.truncation_drift


def _one_device_trainer(accelerator: str) -> pl.Trainer:
    return pl.Trainer(accelerator=accelerator, devices=1, logger=False, enable_checkpointing=False,
                      enable_progress_bar=False, enable_model_summary=False)


def evaluate(module, data, *, prefix: str = "test", accelerator: str = "auto") -> Evaluation:
    """Score ``module`` (a `SurrogateModule`) on ``data`` (a datamodule: its test split; or
    test batches), every sample once.

    Args:
        module: the trained `SurrogateModule`; its `evaluation` is filled and returned.
        data: a `LightningDataModule` (its test split is scored), or the test batches (dataloaders of
            `Trainer.test`).
        prefix: metric key prefix ("test", or e.g. "nearfield").
        accelerator: Lightning's accelerator of the one device ("auto": a GPU when there is one).
    """
    module.test_prefix = prefix
    where = {"datamodule": data} if isinstance(data, pl.LightningDataModule) else {"dataloaders": data}
    _one_device_trainer(accelerator).test(module, verbose=False, **where)
    return module.evaluation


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
