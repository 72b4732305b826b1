"""Final evaluation on one process, and the portable checkpoint.

Test metrics are computed once, over every test sample exactly once: a plain loop over the test
dataloader (no DistributedSampler, which pads and duplicates samples under DDP). The portable
checkpoint is a plain dict of tensors and Python containers, loadable with
`torch.load(path, weights_only=True)`.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import torch
from torch import nn
from torchmetrics.functional.classification import binary_stat_scores

from mcgru.data import Scalers
from mcgru.lightning_module import displacement_metrics
from mcgru.models import build_model


@dataclasses.dataclass
class Evaluation:
    """Predictions of a whole test set in metres, one row per sample.

    Attributes:
        metrics: `<prefix>/mse` (m²), `<prefix>/mae` (m), `<prefix>/r2` pooled over the valid
            steps of all samples, `<prefix>/ci_mean`, `<prefix>/ci_median` (the paper's
            correlation index CI, Pearson per sample over its valid steps, section 3.2),
            `<prefix>/n_samples`; where the case has a truncation drift also the exceedance
            flagging of `exceedance_scores` (`<prefix>/exceed_precision`, `..._recall`,
            `..._tp`, `..._fp`, `..._fn`, `..._tn`).
        prediction: [N, T] predicted displacement (m), every step.
        target: [N, T] simulated displacement (m), NaN after each sample's valid steps.
        valid_steps: [N] valid leading steps of each sample (T for SDOF cases).
        truncation_displacement: [N] |displacement| (m) past which a history is truncated
            (truncation drift x height), inf where the case has no truncation drift.
        status: [N] outcome codes (`mcgru.data.cache.STATUS`).
        ci: [N] correlation index of each sample.
        structure_id, record_id: [N] int; pga: [N] (g).
    """

    metrics: dict[str, float]
    prediction: np.ndarray
    target: np.ndarray
    valid_steps: np.ndarray
    truncation_displacement: np.ndarray
    status: np.ndarray
    ci: np.ndarray
    structure_id: np.ndarray
    record_id: np.ndarray
    pga: np.ndarray

    @property
    def exceeded(self) -> np.ndarray:
        """[N] bool: the simulated drift passed the truncation drift (collapses included)."""
        return self.valid_steps < self.target.shape[1]

    @property
    def predicted_exceeded(self) -> np.ndarray:
        """[N] bool: the predicted |displacement| passes the truncation displacement at some step."""
        return np.abs(self.prediction).max(axis=1) > self.truncation_displacement


def exceedance_scores(exceeded: np.ndarray, predicted: np.ndarray, prefix: str) -> dict[str, float]:
    """How well a surrogate flags exceedance of the truncation drift (true [N], predicted [N]
    bool): `<prefix>/exceed_tp`, `_fp`, `_fn`, `_tn` counts, precision tp / (tp + fp) and
    recall tp / (tp + fn) (NaN when their denominator is 0)."""
    tp, fp, tn, fn, _ = (int(v) for v in binary_stat_scores(torch.as_tensor(predicted).long(),
                                                           torch.as_tensor(exceeded).long()))
    return {f"{prefix}/exceed_tp": float(tp), f"{prefix}/exceed_fp": float(fp),
            f"{prefix}/exceed_fn": float(fn), f"{prefix}/exceed_tn": float(tn),
            f"{prefix}/exceed_precision": tp / (tp + fp) if tp + fp else float("nan"),
            f"{prefix}/exceed_recall": tp / (tp + fn) if tp + fn else float("nan")}


def masked_pearson(prediction: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Pearson correlation of each row [B, T] over its steps where ``mask`` [B, T] is True -> [B]
    (NaN for a row that is constant on its valid steps)."""
    prediction, target, weight = prediction.double(), target.double(), mask.double()
    count = weight.sum(dim=1, keepdim=True)
    dp = (prediction - (prediction * weight).sum(1, keepdim=True) / count) * weight
    dt = (target - (target * weight).sum(1, keepdim=True) / count) * weight
    return (dp * dt).sum(1) / ((dp * dp).sum(1) * (dt * dt).sum(1)).sqrt()


def pick_device(accelerator: str = "auto") -> torch.device:
    """The device of a one-process evaluation: CUDA when asked for (or "auto") and present."""
    if accelerator in ("auto", "gpu", "cuda") and torch.cuda.is_available():
        return torch.device("cuda")
    return torch.device("cpu")


@torch.no_grad()
def evaluate(network: nn.Module, dataloader, scalers: dict[str, torch.Tensor], *,
             prefix: str = "test", device: torch.device | str = "cpu") -> Evaluation:
    """Predict every batch of `dataloader` and score it in metres, over the valid steps.

    Args:
        network: forward(ground_motion [B,T,1], structure [B,2]) -> normalised [B,T,1].
        dataloader: yields the datamodule's batches (normalised, with mask, ids, pga, status
            and truncation displacement).
        scalers: scaler state of the data the network was trained on.
        prefix: metric key prefix ("test", or e.g. "nearfield").
    """
    device = torch.device(device)
    network = network.to(device).eval()
    metres = Scalers.from_state(scalers).denormalize
    metrics = displacement_metrics(prefix, sync=False).to(device)
    keys = ("prediction", "target", "valid_steps", "truncation_displacement", "status", "ci",
            "structure_id", "record_id", "pga")
    parts: dict[str, list] = {k: [] for k in keys}
    for batch in dataloader:
        normalised = network(batch["ground_motion"].to(device), batch["structure"].to(device))
        prediction = metres("response", normalised.float().cpu())[..., 0]  # [B, T] m
        target = metres("response", batch["response"].float())[..., 0]
        mask = batch["mask"][..., 0]  # [B, T]
        metrics.update(prediction[mask].to(device), target[mask].to(device))
        values = {"prediction": prediction, "target": target.masked_fill(~mask, float("nan")),
                  "valid_steps": mask.sum(dim=1), "ci": masked_pearson(prediction, target, mask),
                  **{key: batch[key] for key in ("truncation_displacement", "status", "structure_id",
                                                 "record_id", "pga")}}
        for key, value in values.items():
            parts[key].append(torch.as_tensor(value).cpu().numpy())
    if not parts["prediction"]:
        raise ValueError("the test dataloader yielded no samples")
    arrays = {k: np.concatenate(v) for k, v in parts.items()}
    scores = {k: float(v) for k, v in metrics.compute().items()}
    scores[f"{prefix}/ci_mean"] = float(np.nanmean(arrays["ci"]))
    scores[f"{prefix}/ci_median"] = float(np.nanmedian(arrays["ci"]))
    scores[f"{prefix}/n_samples"] = float(len(arrays["ci"]))
    evaluation = Evaluation(metrics=scores, **arrays)
    if np.isfinite(evaluation.truncation_displacement).any():
        scores.update(exceedance_scores(evaluation.exceeded, evaluation.predicted_exceeded, prefix))
    return evaluation


def save_checkpoint(path: str | Path, network: nn.Module, *, config: dict,
                    scalers: dict[str, torch.Tensor], train_ranges: dict[str, list[float]],
                    metrics: dict[str, float], model_name: str, model_kwargs: dict) -> Path:
    """Write the portable checkpoint (a dict of tensors and plain containers) to `path`.

    Args:
        train_ranges: {"mass": [min, max] kg, "stiffness": [min, max] N/m, "pga": [min, max] g}
            of the training data (predict refuses inputs outside unless told otherwise).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save({
        "state_dict": {k: v.detach().cpu() for k, v in network.state_dict().items()},
        "config": config,
        "scalers": {k: v.detach().cpu() for k, v in scalers.items()},
        "model_name": model_name,
        "model_kwargs": dict(model_kwargs),
        "train_ranges": {k: [float(a) for a in v] for k, v in train_ranges.items()},
        "metrics": {k: float(v) for k, v in metrics.items()},
    }, path)
    return path


CHECKPOINT_KEYS = ("state_dict", "config", "scalers", "model_name", "model_kwargs", "train_ranges")
"""What `save_checkpoint` writes and `read_checkpoint` requires."""


def _file_kind(path: Path) -> str:
    """What a file that `torch.load` cannot read looks like, for an error message."""
    with open(path, "rb") as raw:
        head = raw.read(4096)
    if not head:
        return "an empty file"
    if head.startswith(b"PK\x03\x04"):
        return "a zip archive (torch's format) that is damaged or holds more than tensors and plain containers"
    try:
        head.decode("utf-8")
    except UnicodeDecodeError:
        return "binary data, not a torch file"
    return "a text file" if b"\0" not in head else "binary data, not a torch file"


def read_checkpoint(path: str | Path) -> dict:
    """The portable checkpoint's dict, loaded with `weights_only=True`.

    Raises:
        ValueError: one line naming the file and what it is, when it is not a portable mcgru
            checkpoint (missing, a directory, not a torch file, a Lightning training checkpoint,
            a torch file without the keys of `CHECKPOINT_KEYS`).
    """
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"checkpoint {path}: {'is a directory' if path.is_dir() else 'no such file'}")
    try:
        content = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # torch raises many types, with messages of many lines
        raise ValueError(f"checkpoint {path} is {_file_kind(path)}: torch.load(weights_only=True) "
                         f"cannot read it ({type(err).__name__})") from None
    if not isinstance(content, dict):
        raise ValueError(f"checkpoint {path} holds a {type(content).__name__}, not an mcgru checkpoint")
    if "pytorch-lightning_version" in content or "optimizer_states" in content:
        raise ValueError(f"checkpoint {path} is a Lightning training checkpoint (epoch {content.get('epoch')}), "
                         "which only --resume reads; predict and evaluate read a run's portable "
                         "checkpoint/best.pt (or give the RUN_ID)")
    missing = [key for key in CHECKPOINT_KEYS if key not in content]
    if missing:
        raise ValueError(f"checkpoint {path} is a torch file but not an mcgru checkpoint "
                         f"(no {', '.join(missing)})")
    return content


def load_checkpoint(path: str | Path) -> tuple[nn.Module, dict, dict[str, torch.Tensor]]:
    """(network in eval mode, config, scalers) from a portable checkpoint (`ValueError` as
    `read_checkpoint`, or when its weights do not fit its model)."""
    content = read_checkpoint(path)
    network = build_model(content["model_name"], **content["model_kwargs"])
    try:
        network.load_state_dict(content["state_dict"])
    except RuntimeError as err:
        raise ValueError(f"checkpoint {path}: its weights do not fit model {content['model_name']} "
                         f"({str(err).splitlines()[0]})") from None
    return network.eval(), content["config"], content["scalers"]


def outside_training(train_ranges: dict[str, list[float]], **values: float) -> list[str]:
    """Which of `values` (mass kg, stiffness N/m, pga g) lie outside the training ranges."""
    problems = []
    for name, value in values.items():
        low, high = train_ranges[name]
        if not low <= value <= high:
            problems.append(f"{name} = {value:g} outside the training range [{low:g}, {high:g}]")
    return problems


@torch.no_grad()
def predict_response(network: nn.Module, scalers: dict[str, torch.Tensor],
                     ground_acceleration: np.ndarray, structure: np.ndarray) -> np.ndarray:
    """Displacement (m) [n, T] of structures [n, 2] (mass kg, stiffness N/m) under ground
    accelerations [n, T] (m/s², prepared at dt 0.02 s)."""
    scaler = Scalers.from_state(scalers)
    ground_motion = scaler.normalize(
        "ground_motion", torch.as_tensor(ground_acceleration, dtype=torch.float32)[..., None])
    structure = scaler.normalize("structure", torch.as_tensor(structure, dtype=torch.float32))
    normalised = network.eval()(ground_motion, structure)
    return scaler.denormalize("response", normalised)[..., 0].numpy()
