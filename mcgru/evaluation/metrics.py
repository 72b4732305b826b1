"""Every metric of the project, and its key, defined once.

Response metrics are in the responses' physical units (metres for the paper's displacements)
over the valid steps of each sample (all steps for SDOF cases; the column's histories up to the
truncation drift): MSE (unit²), MAE (unit) and R² pooled over every valid step of every sample
and every response; with several responses also per response (`response_key`:
``test/<response>/mae``). CI (the paper's correlation index, section 3.2) is the Pearson
correlation of each sample over its valid steps (of all its responses). Exceedance flagging
scores whether a surrogate sees a structure pass the truncation drift (collapses included).
"""

from __future__ import annotations

import re

import torch
from torchmetrics import MeanAbsoluteError, MeanSquaredError, Metric, MetricCollection, R2Score
from torchmetrics.functional.classification import binary_stat_scores

from mcgru.units import DIMENSIONLESS, common_unit, display, squared

TRAIN_LOSS = "train/loss"
VAL_LOSS = "val/loss"
VAL_MSE = "val/mse"
VAL_MAE = "val/mae"
VAL_R2 = "val/r2"
VAL_R2_OF = "val/{}/r2"
"""`val/r2` of one validation structure, by its index: `val/1/r2` for structure `val/1`
(`val_r2_key`)."""
TEST_MSE = "test/mse"
TEST_MAE = "test/mae"
TEST_R2 = "test/r2"
TEST_CI_MEAN = "test/ci_mean"
TEST_CI_MEDIAN = "test/ci_median"
TEST_SAMPLES = "test/n_samples"
"""Metric keys (MLflow names, `train()`'s return keys); a test set other than the far-field one
uses its own prefix (e.g. ``nearfield/r2``)."""

UNITS: dict[str, tuple[str, str]] = {
    "loss": ("1", "MSE of the normalised responses (targets scaled to [-1, 1]), over the valid steps"),
    "mse": ("m²", "mean squared error of the responses (m²: the displacements of the paper's cases; in "
            "general the responses' unit squared), pooled over every valid step of every sample"),
    "mae": ("m", "mean absolute error of the responses (m: displacements; in general the responses' unit), "
            "pooled over every valid step of every sample"),
    "r2": ("1", "coefficient of determination R², pooled over every valid step of every sample"),
    "ci_mean": ("1", "mean over the samples of the correlation index CI (Pearson per sample, paper section 3.2)"),
    "ci_median": ("1", "median over the samples of the correlation index CI"),
    "n_samples": ("count", "test samples scored (structure x record x PGA)"),
    "exceed_tp": ("count", "samples past the truncation drift, flagged by the surrogate"),
    "exceed_fp": ("count", "samples within the truncation drift, flagged by the surrogate"),
    "exceed_fn": ("count", "samples past the truncation drift, not flagged"),
    "exceed_tn": ("count", "samples within the truncation drift, not flagged"),
    "exceed_precision": ("1", "exceedance flagging precision tp / (tp + fp)"),
    "exceed_recall": ("1", "exceedance flagging recall tp / (tp + fn)"),
    "coverage": ("1", "share of the valid steps inside the calibrated band (coverage_90: the 90 % band, "
                 "mcgru.evaluation.intervals)"),
    "peak_coverage": ("1", "share of the samples whose peak |response| lies inside its calibrated peak band"),
    "drift_coverage": ("1", "share of the samples whose peak drift lies inside its calibrated band"),
    "width": ("m", "mean width of the calibrated band over the valid steps (m: displacements; in general the "
              "responses' unit)"),
    "relative_width": ("1", "mean width of the calibrated band over the RMS of the simulated responses"),
    "novelty_mean": ("1", "mean out-of-range score (1: as far from the training structures as they are from "
                     "each other)"),
    "best_epoch": ("epoch", "epoch of the best checkpoint (lowest val/loss)"),
    "epoch": ("epoch", "Lightning's epoch counter"),
}
"""Unit and meaning of every metric by its name after the prefix (``test/mae`` -> ``mae``):
``1`` is dimensionless. The keys of `mcgru.comparison` runs (``<model>/mae``) use the same names."""
UNITS |= {f"band_{name}": (unit, f"{text}; the flag: the calibrated peak-drift band's upper bound past the "
                                 "truncation drift, not the point prediction")
          for name, (unit, text) in list(UNITS.items()) if name.startswith("exceed_")}
"""The exceedance scores of the band's flag (``test/band90_exceed_recall``, `Evaluation.band_exceeded`)."""


def response_key(prefix: str, response: str, name: str) -> str:
    """The key of metric ``name`` of one response: ``response_key("test", "roof", "mae")`` ->
    ``"test/roof/mae"`` (logged where a simulator gives several responses)."""
    return f"{prefix}/{response}/{name}"


def val_r2_key(structure: str) -> str:
    """`VAL_R2_OF` of a validation structure's name (``"val/1"`` -> ``"val/1/r2"``)."""
    return VAL_R2_OF.format(structure.rpartition("/")[2])


_LEVEL = re.compile(r"_\d+(?:\.\d+)?$|(?<=^band)\d+(?:\.\d+)?")


def base_name(key: str) -> str:
    """A metric's name after its prefix without the band's level: ``test/coverage_90`` ->
    ``coverage``, ``test/band90_exceed_recall`` -> ``band_exceed_recall``."""
    return _LEVEL.sub("", key.rsplit("/", 1)[-1])


def unit(key: str) -> str:
    """Unit of metric ``key`` (``"test/mae"`` -> ``"m"``); ``"?"`` for a key not in `UNITS`."""
    return UNITS.get(base_name(key), ("?", ""))[0]


class PooledR2(R2Score):
    """R² = 1 − RSS / TSS pooled over every value seen, at any scale (NaN for a constant target).

    torchmetrics' `R2Score` scores RSS or TSS within an absolute 1e-4 of zero as exactly 0
    (torchmetrics 1.x, "near constant targets"): displacements in metres have RSS of that size
    for any small or accurate subset, which silently became R² = 1.0. Same states, update and
    distributed reduction as `R2Score`; only the final formula differs.
    """

    def compute(self) -> torch.Tensor:
        tss = self.sum_squared_error - self.sum_error ** 2 / self.total
        return 1 - self.residual / tss


class SubsetR2(Metric):
    """`PooledR2` of each subset (structure) at once: update with flat prediction, target [N]
    (metres) and the subset index [N] of each value (0 .. n_subsets - 1); compute -> [n_subsets]
    (NaN for a subset with no value or a constant target; torchmetrics returns a 0-dim tensor
    for one subset). Sums reduce over DDP ranks."""

    full_state_update = False

    def __init__(self, n_subsets: int, **kwargs):
        super().__init__(**kwargs)
        for name in ("count", "sum_target", "sum_target_squared", "residual"):
            self.add_state(name, torch.zeros(n_subsets, dtype=torch.float64), dist_reduce_fx="sum")

    def update(self, prediction: torch.Tensor, target: torch.Tensor, subset: torch.Tensor) -> None:
        target, prediction = target.double(), prediction.double()
        self.count.index_add_(0, subset, torch.ones_like(target))
        self.sum_target.index_add_(0, subset, target)
        self.sum_target_squared.index_add_(0, subset, target.square())
        self.residual.index_add_(0, subset, (target - prediction).square())

    def compute(self) -> torch.Tensor:
        tss = self.sum_target_squared - self.sum_target.square() / self.count
        return 1 - self.residual / tss


def r2_score(prediction: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """`PooledR2` of one set of values (any shape)."""
    metric = PooledR2()
    metric.update(prediction.flatten(), target.flatten())
    return metric.compute()


def displacement_metrics(prefix: str, *, sync: bool = True) -> MetricCollection:
    """MSE (m²), MAE (m) and R² pooled over every value it is updated with.

    Update with flat tensors: predicted and true displacement in metres, shape [N].
    ``sync=False`` for a one-process evaluation (no gather even if a process group is still up).
    """
    options = {"sync_on_compute": sync}
    return MetricCollection({"mse": MeanSquaredError(**options),
                             "mae": MeanAbsoluteError(**options), "r2": PooledR2(**options)},
                            prefix=f"{prefix}/")


def valid_steps(mask: torch.Tensor, *tensors: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """The valid steps (``mask`` [B, T, 1] True) of each tensor [B, T, R], flattened; the whole
    tensors when every step is valid (SDOF cases: the same numbers, digit for digit, as
    without a mask)."""
    if bool(mask.all()):
        return tensors
    return tuple(tensor[mask.expand_as(tensor)] for tensor in tensors)


def masked_pearson(prediction: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Pearson correlation of each sample [B, T, R] over its steps where ``mask`` [B, T, 1] is
    True, all its responses together -> [B] (NaN for a sample constant on its valid steps)."""
    mask = mask.expand_as(prediction)
    prediction, target, mask = (t.reshape(len(t), -1) for t in (prediction, target, mask))  # [B, T R]
    prediction, target, weight = prediction.double(), target.double(), mask.double()
    count = weight.sum(dim=1, keepdim=True)
    dp = (prediction - (prediction * weight).sum(1, keepdim=True) / count) * weight
    dt = (target - (target * weight).sum(1, keepdim=True) / count) * weight
    return (dp * dt).sum(1) / ((dp * dp).sum(1) * (dt * dt).sum(1)).sqrt()


def exceedance_scores(exceeded, predicted, prefix: str) -> dict[str, float]:
    """How well a surrogate flags exceedance of the truncation drift (true [N], predicted [N]
    bool): `<prefix>/exceed_tp`, `_fp`, `_fn`, `_tn` counts, precision tp / (tp + fp) and
    recall tp / (tp + fn) (NaN when their denominator is 0)."""
    tp, fp, tn, fn, _ = (int(v) for v in binary_stat_scores(torch.as_tensor(predicted).long(),
                                                           torch.as_tensor(exceeded).long()))
    return {f"{prefix}/exceed_tp": float(tp), f"{prefix}/exceed_fp": float(fp),
            f"{prefix}/exceed_fn": float(fn), f"{prefix}/exceed_tn": float(tn),
            f"{prefix}/exceed_precision": tp / (tp + fp) if tp + fp else float("nan"),
            f"{prefix}/exceed_recall": tp / (tp + fn) if tp + fn else float("nan")}


def metric_display(key: str, signature=None) -> tuple[float, str]:
    """(factor from the logged SI value, unit) in which metric ``key`` is printed: MSE and MAE
    in the unit of the responses (of ``signature``'s responses, else `mcgru.evaluation.metrics.UNITS`'
    metres), metres as mm as the tables show them; the others as `UNITS` gives them ("1" for a
    dimensionless one)."""
    name, si = base_name(key), unit(key)
    if name in ("mse", "mae", "width") and signature is not None:
        parts = key.split("/")  # test/mae, or test/<response>/mae of one response
        units = [r.unit for r in signature.responses if len(parts) < 3 or r.name == parts[-2]]
        si = common_unit(units or [r.unit for r in signature.responses])
        si = squared(si) if name == "mse" else si
    return display(si)


def printed(text: str, unit: str) -> str:
    """``49.31 mm``, ``-3.936 (-)``: a printed metric value and its unit, a dimensionless one
    (`mcgru.units.DIMENSIONLESS`) as "(-)", as the comparison table heads its column "R² (-)"."""
    return f"{text} (-)" if unit in DIMENSIONLESS else f"{text} {unit}"


def metric(key: str, value: float, signature=None, spec: str = ".4g") -> str:
    """``test/mae 49.31 mm``: a metric's name, its value (SI, as logged) in the unit of
    `metric_display` formatted by ``spec``, and that unit."""
    factor, unit = metric_display(key, signature)
    return f"{key} {printed(format(value * factor, spec), unit)}"


def metric_lines(metrics: dict, signature=None) -> list[str]:
    """``test/mae   49.31 mm``: one line per metric, its name padded to the longest (18
    characters at least), 4 significant digits as in the comparison table, its unit last
    (`metric_display`); keys that are not numbers (``run_id``) with their value as it is."""
    width = max([18, *map(len, metrics)])
    lines = []
    for key, value in metrics.items():
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            factor, unit = metric_display(key, signature)
            lines.append(f"{key:{width}s} {printed(f'{value * factor:>10.4g}', unit)}")
        else:
            lines.append(f"{key:{width}s} {value}")
    return lines
