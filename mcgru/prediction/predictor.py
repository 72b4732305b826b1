"""Predictions of a trained surrogate, checked against its training ranges: the one place that the
Python API (`mcgru.load`), `mcgru predict` (one record or a batch) and the MLflow model share.

A structure is given in its own terms, the inputs of the model's simulator (the column's height m
and axial ratio), whose features are derived as the dataset derived them; or by the network's
features (mass kg, stiffness N/m). Its inputs, its features and the PGA are checked against the
ranges of the training data that the checkpoint carries; outside them a prediction is refused
unless extrapolation is allowed (each problem is then a warning). Records are predicted at the
step the model was trained at (`Predictor.dt`, 0.02 s); one at another step is resampled to it
first, anti-aliased, as the datasets' records were (`mcgru.data.groundmotions.resample`).
"""

from __future__ import annotations

import dataclasses
import warnings
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path

import numpy as np

EXTRAPOLATION_HINT = "pass allow_extrapolation=True"
"""How a Python caller predicts outside the training ranges anyway (the CLI's: --allow-extrapolation)."""


class ExtrapolationWarning(UserWarning):
    """A prediction outside the training ranges, made because extrapolation was allowed."""


def _names(names: Iterable[str]) -> str:
    return ", ".join(names) or "(none)"


@dataclasses.dataclass(frozen=True)
class Structure:
    """A structure as it was given: its inputs (None when given by its features) and its
    features (given, or derived from the inputs), {name: value} in the signature's units."""

    inputs: dict[str, float] | None
    features: dict[str, float]

    @property
    def known(self) -> dict[str, float]:
        """Every value known of the structure: its features and its inputs."""
        return {**self.features, **(self.inputs or {})}


def structure_of(signature, given: Mapping[str, float], *, spell: Callable[[Iterable[str]], str] = _names) -> Structure:
    """The `Structure` given by the simulator's inputs (the features derived as the dataset
    derived them) or by the network's features; ValueError naming what was given and the two
    valid sets of names (written by ``spell``: keywords here, flags in the CLI) otherwise."""
    from mcgru import simulate

    if set(given) == set(signature.input_names):
        inputs = signature.check_inputs(given)
        derived = simulate.get(signature.simulator).features_of(
            {name: np.array([value]) for name, value in inputs.items()}, signature.model_options)[0]
        return Structure(inputs, dict(zip(signature.feature_names, map(float, derived))))
    if set(given) == set(signature.feature_names):
        return Structure(None, {name: float(given[name]) for name in signature.feature_names})
    features = "" if set(signature.feature_names) == set(signature.input_names) else (
        f" or by its features {spell(signature.feature_names)}")
    raise ValueError(f"the model takes a structure by its inputs {spell(signature.input_names)}{features}, "
                     f"got {spell(given)}")


def out_of_range(signature, ranges: dict, structure: Structure, pga: float) -> list[str]:
    """What lies outside the training ``ranges`` (`SurrogateModule.ranges`): the inputs (when
    given), the features not among them, the PGA (g); one line each."""
    from mcgru.surrogate import checkpoints

    units = {q.name: q.unit for q in (*signature.inputs, *signature.features)} | {"pga": "g"}
    inputs = structure.inputs or {}
    problems = checkpoints.outside_training(ranges["inputs"], inputs, units) if structure.inputs else []
    problems += checkpoints.outside_training(
        ranges["features"], {k: v for k, v in structure.features.items() if k not in inputs}, units)
    return problems + checkpoints.outside_training({"pga": ranges["pga"]}, {"pga": pga}, units)


def refuse_outside(problems: Sequence[list[str]], *, allow_extrapolation: bool, hint: str = EXTRAPOLATION_HINT,
                   labels: Sequence[str] | None = None) -> list[str]:
    """The warnings of the samples' range ``problems`` (one list per sample, named by ``labels``
    when there are several) when ``allow_extrapolation``; else ValueError listing every sample
    outside the training ranges and saying how to predict anyway (``hint``)."""
    outside = [(label, sample) for label, sample in zip(labels or [None] * len(problems), problems) if sample]
    if allow_extrapolation:
        return [f"{label}: {p}" if label else p for label, sample in outside for p in sample]
    if not outside:
        return []
    named = [label for label, _ in outside if label]
    lead = f"{', '.join(named)} {'lies' if len(named) == 1 else 'lie'} outside the training ranges: " if named else ""
    lines = "; ".join(f"{label}: {', '.join(sample)}" if label else "; ".join(sample) for label, sample in outside)
    raise ValueError(f"{lead}{lines} (the model was not trained there; {hint} to predict anyway)")


@dataclasses.dataclass(frozen=True)
class HistorySummary:
    """Peak and residual of one predicted history, and its drift.

    Attributes:
        peak: [R] max |x| of each response, in its unit.
        residual: [R] |mean of the last `mcgru.data.cache.summary.RESIDUAL_WINDOW_S`| of each response.
        peak_drift, residual_drift: the largest |drift| of the simulator's drifts
            (`mcgru.simulate.Signature.drift_histories`, a ratio) over the steps, and of their
            residuals; None without drifts or when the structure was given by its features.
        exceeded: the peak drift passes the case's truncation drift (as the evaluation's
            exceedance); None where either is unknown.
    """

    peak: np.ndarray
    residual: np.ndarray
    peak_drift: float | None
    residual_drift: float | None
    exceeded: bool | None


def summarize(signature, responses: np.ndarray, structure: Structure, dt: float,
              truncation_drift: float | None) -> HistorySummary:
    """The `HistorySummary` of responses [T, R] at step ``dt`` (s) of ``structure``."""
    from mcgru.data.cache.summary import RESIDUAL_WINDOW_S

    window = max(1, round(RESIDUAL_WINDOW_S / dt))
    peak, residual = np.abs(responses).max(axis=0), np.abs(responses[-window:].mean(axis=0))  # [R]
    lengths = {drift.length: structure.known.get(drift.length) for drift in signature.drifts}
    if not lengths or None in lengths.values():
        return HistorySummary(peak, residual, None, None, None)
    drifts = signature.drift_histories(responses, lengths)  # [T, D]
    peak_drift, residual_drift = float(np.abs(drifts).max()), float(np.abs(drifts[-window:].mean(axis=0)).max())
    exceeded = None if truncation_drift is None else bool(peak_drift > truncation_drift)
    return HistorySummary(peak, residual, peak_drift, residual_drift, exceeded)


def report(signature, summary: HistorySummary, truncation_drift: float | None,
           spell: Callable[[Iterable[str]], str] = _names) -> list[str]:
    """One line per response (peak |x| and residual, in its unit), and the drift's (in %)."""
    lines = [f"{r.name}: peak |x| {summary.peak[i]:.4g} {r.unit}, residual {summary.residual[i]:.4g} {r.unit}"
             for i, r in enumerate(signature.responses)]
    if not signature.drifts:
        return lines
    drifts = ", ".join(drift.label for drift in signature.drifts)
    if summary.peak_drift is None:
        return [*lines, f"drift: give the inputs ({spell(signature.input_names)}) to see {drifts}"]
    exceedance = "" if summary.exceeded is None else (
        f" ({'past' if summary.exceeded else 'within'} the truncation drift {100 * truncation_drift:.3g} %)")
    return [*lines, f"drift ({drifts}): peak {100 * summary.peak_drift:.3g} %, "
                    f"residual {100 * summary.residual_drift:.3g} %{exceedance}"]


def truncation_drift_of(case: str) -> float | None:
    """The case's truncation drift (a ratio), None where it has none or is not installed here."""
    from mcgru.data import cases

    try:
        drift = cases.load_case(case).get("truncation_drift")
    except ValueError:
        return None
    return None if drift is None else float(drift)


def response_columns(signature) -> list[str]:
    """CSV column names of the responses: ``<name>_<unit>`` (``displacement_m``, ``floor_1_m``;
    the name alone for a dimensionless response)."""
    from mcgru.units import DIMENSIONLESS

    def plain(unit):
        return "".join(c if c.isalnum() else "_" for c in unit.replace("²", "2")).strip("_")
    return [r.name if r.unit in DIMENSIONLESS else f"{r.name}_{plain(r.unit)}" for r in signature.responses]


class Predictor:
    """A trained surrogate with its signature and training ranges (`mcgru.load`).

    Attributes:
        signature: what the network takes and gives by name and unit (`mcgru.simulate.Signature`).
        ranges: the training data's [min, max]: {"inputs": {name: [min, max]}, "features":
            {...}, "pga": [min, max] (g)}.
        dt: the step (s) of the records the model was trained at (and predicts at).
        case, model: the case and network it was trained as.
        truncation_drift: the case's truncation drift (ratio), None without one.
    """

    def __init__(self, module, source: str = ""):
        from mcgru.data.groundmotions import DT

        self.module, self.source = module, source
        self.signature, self.ranges, self.dt = module.signature, module.ranges(), DT
        self.case, self.model = module.hparams.config["case"], module.hparams.model["name"]
        self.truncation_drift = truncation_drift_of(self.case) if self.signature.drifts else None

    @classmethod
    def from_checkpoint(cls, path: str | Path) -> Predictor:
        """The predictor of a checkpoint file (`mcgru.surrogate.checkpoints.load_module`: ValueError naming it)."""
        from mcgru.surrogate import checkpoints

        return cls(checkpoints.load_module(path), str(path))

    def __repr__(self) -> str:
        return (f"Predictor({self.model} on {self.case}: {', '.join(self.signature.input_names)} -> "
                f"{', '.join(self.signature.response_names)}, from {self.source or 'a module'})")

    def structure(self, given: Mapping[str, float], **options) -> Structure:
        """`structure_of` the model's signature."""
        return structure_of(self.signature, given, **options)

    def problems(self, structure: Structure, pga: float) -> list[str]:
        """`out_of_range` of the model's training ranges."""
        return out_of_range(self.signature, self.ranges, structure, pga)

    def responses(self, ground_accelerations: np.ndarray, structures: Sequence[Structure]) -> np.ndarray:
        """Responses [n, T, R] (their units) under ground accelerations [n, T] (m/s², at `dt`),
        unchecked: what `predict_many` runs after its checks."""
        from mcgru.evaluation import predict

        features = np.array([[s.features[name] for name in self.signature.feature_names] for s in structures])
        return predict(self.module, ground_accelerations, features.reshape(len(structures), -1), accelerator="cpu")

    def at_model_step(self, ground_acceleration, dt: float) -> np.ndarray:
        """A record [T] (m/s²) at step ``dt`` (s) at the model's step `dt`: [T * dt / self.dt]."""
        from mcgru.data.groundmotions import resample

        return resample(ground_acceleration, dt, self.dt)

    def predict(self, ground_acceleration, dt: float, *, allow_extrapolation: bool = False,
                **structure: float) -> np.ndarray:
        """Responses [T', R] (`signature.responses`, in their units) of a structure under a record.

        Args:
            ground_acceleration: [T] m/s², as recorded (not windowed nor scaled here; its PGA is
                its peak |value| / g).
            dt: its step (s); another step than `dt` is resampled to it first, so the responses
                come at the model's step: T' = T * dt / self.dt steps.
            allow_extrapolation: predict outside the training ranges too, with an
                `ExtrapolationWarning` per problem (else ValueError naming each).
            structure: the simulator's inputs (``height=1.6, axial_ratio=0.38``) or the network's
                features (``mass=200, stiffness=60e3``), in their units.
        """
        return self.predict_many([ground_acceleration], dt, [structure], allow_extrapolation=allow_extrapolation)[0]

    def predict_many(self, ground_accelerations, dt: float, structures: Sequence[Mapping[str, float]], *,
                     allow_extrapolation: bool = False) -> np.ndarray:
        """Responses [n, T', R] of n (record, structure) pairs, the i-th record with the i-th
        structure (to cross every record with every structure, pair them first, e.g. with
        `itertools.product`).

        Args:
            ground_accelerations: [n, T] m/s² (n records of one length), at step ``dt`` (s).
            dt: their step (s); another step than `dt` is resampled to it first (`at_model_step`).
            structures: n mappings, each as the keywords of `predict`.
            allow_extrapolation: predict outside the training ranges too, with an
                `ExtrapolationWarning` per problem (else ValueError naming each).

        Every pair is checked before any is predicted (`prepare`).
        """
        records, checked = self.prepare(ground_accelerations, dt, structures, allow_extrapolation=allow_extrapolation)
        if len({len(record) for record in records}) > 1:
            raise ValueError(f"the records differ in length ({sorted({len(r) for r in records})} steps at "
                             f"{self.dt} s): give records of one length")
        return self.responses(np.stack(records), checked)

    def prepare(self, ground_accelerations, dt: float | Sequence[float], structures: Sequence[Mapping[str, float]],
                *, allow_extrapolation: bool = False, hint: str = EXTRAPOLATION_HINT,
                label: str = "sample") -> tuple[list[np.ndarray], list[Structure]]:
        """The n records at the model's step [T_i] (m/s²) and n `Structure`, each record's PGA and
        structure checked against the training ranges before any is returned: ValueError
        listing the pairs outside them ("<label> i", counted from 0) unless
        ``allow_extrapolation`` (then an `ExtrapolationWarning` each). ``dt``: one step (s)
        for all records, or one each."""
        from mcgru.units import G

        steps = [dt] * len(ground_accelerations) if np.ndim(dt) == 0 else list(dt)
        records = [self.at_model_step(record, step) for record, step in zip(ground_accelerations, steps, strict=True)]
        if len(records) != len(structures):
            raise ValueError(f"{len(records)} records but {len(structures)} structures: give one structure per record")
        checked = [self.structure(given) for given in structures]
        problems = [self.problems(s, float(np.abs(r).max()) / G) for s, r in zip(checked, records)]
        labels = [f"{label} {i}" for i in range(len(records))] if len(records) > 1 else None
        for line in refuse_outside(problems, allow_extrapolation=allow_extrapolation, hint=hint, labels=labels):
            warnings.warn(f"extrapolating: {line}", ExtrapolationWarning, stacklevel=3)
        return records, checked


def load(run_id_or_checkpoint: str | Path, tracking_uri: str | None = None) -> Predictor:
    """The `Predictor` of a checkpoint file (``best.pt``, a run's Lightning ``.ckpt``) or of an
    MLflow run id (its ``checkpoint/best.pt`` in the store of ``tracking_uri``, default: the
    configured one); ValueError naming the file or the store searched otherwise."""
    from mcgru.tracking import checkpoint_source

    path, run_id, _ = checkpoint_source(str(run_id_or_checkpoint), tracking_uri)
    predictor = Predictor.from_checkpoint(path)
    predictor.source = run_id or str(path)
    return predictor
