"""Predictions of a trained surrogate, checked against its training ranges: the one place that the
Python API (`mcgru.load`), `mcgru predict` (one record or a batch) and the MLflow model share.

A structure is given in its own terms, the inputs of the model's simulator (the column's height m
and axial ratio), whose features are derived as the dataset derived them; or by the network's
features (mass kg, stiffness N/m). Its inputs, its features and the PGA are checked against the
ranges of the training data that the checkpoint carries; outside them a prediction is refused
unless extrapolation is allowed (each problem is then a warning), and beyond `EXTRAPOLATION_LIMIT`
times those ranges it is refused even then. Records are predicted at the step the model was
trained at (`Predictor.dt`, 0.02 s); one at another step is resampled to it first, anti-aliased,
as the datasets' records were (`mcgru.data.groundmotions.resample`).

What one call of `Predictor.prepare` (`predict`, `predict_many`, one request of the served
model) may ask is bounded by the limits below (`MAX_ROWS`, `MIN_DT_S` .. `MAX_DT_S`,
`MAX_RECORD_SAMPLES`, `MAX_DURATION_S`, `MAX_REQUEST_STEPS`): every record, step and structure is
checked against them, and against the training ranges, before any record is resampled, any
feature derived or the network run; each refusal is one ValueError line naming the value, the
limit and the valid range.
"""

from __future__ import annotations

import dataclasses
import math
import threading
import warnings
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path

import numpy as np

EXTRAPOLATION_HINT = "pass allow_extrapolation=True"
"""How a Python caller predicts outside the training ranges anyway (the CLI's: --allow-extrapolation)."""

MAX_ROWS = 1000
"""The most (record, structure) pairs of one call (one request of the served model): 1000
records of 30 s are 1.5 million network steps, about 4 s on one core for the default network
(MC-GRU, hidden 64, 2 layers; measured with one torch thread on a shared 2-core machine); more
is a batch for `mcgru predict --batch`, or several requests."""

MIN_DT_S = 1e-4
"""The finest record step accepted, s (10 kHz): ten times finer than the finest strong-motion
sampling in use (1 kHz); with `MAX_RECORD_SAMPLES` a record this fine holds 10 s."""

MAX_DT_S = 0.1
"""The coarsest record step accepted, s (10 Hz): such a record holds nothing above 5 Hz (its
Nyquist frequency), about the natural frequencies of the structures (the column's up to 10 Hz),
and is upsampled five-fold to the model's 0.02 s; coarser is not an earthquake record to predict from."""

MAX_RECORD_SAMPLES = 100_000
"""The most samples of one record as given: 500 s at 0.005 s, 1000 s at the model's 0.02 s (the
longest strong-motion records, of the 2011 Tohoku earthquake, last about 300 s); a record of
this length is resampled in a few ms."""

MAX_DURATION_S = 600.0
"""The longest record accepted (samples × dt), s: 30,000 steps at the model's 0.02 s, twice the
longest strong-motion records; it bounds the resampled length whatever the step."""

MAX_REQUEST_STEPS = 3_000_000
"""The most network steps of one call: the records' lengths at the model's step, summed (twice
`MAX_ROWS` records of the datasets' 1500 steps): about 9 s on one core for the default network
(as `MAX_ROWS`); the answer then holds that many values per response (24 MB of float64)."""

EXTRAPOLATION_LIMIT = 100.0
"""How far beyond its training range a quantity may lie even when extrapolation is allowed: a
positive range [low, high] stretches to [low / 100, high × 100] (others by 99 times their
width each way). Beyond it a surrogate says nothing, the network's float32 inputs may
overflow, and degenerate structures reach the simulator (a column of height 1e-300 m makes
OpenSees end the whole process: a zero-length element)."""

DERIVE_LOCK = threading.Lock()
"""Held around every derivation of a structure's features (its simulator's ``derive``): the
column's and the frame's build and wipe a model in OpenSees' one domain per process, which two
threads (two requests of MLflow's scoring server) would build over each other."""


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


def _units(signature) -> dict[str, str]:
    return {q.name: q.unit for q in (*signature.inputs, *signature.features)} | {"pga": "g"}


def _number(name: str, value, unit: str) -> float:
    """``value`` as a float; ValueError naming it (and its unit) when it is not a number."""
    from mcgru.units import DIMENSIONLESS

    try:
        return float(value)
    except (TypeError, ValueError):
        valid = "a number" if unit in DIMENSIONLESS else f"a number ({unit})"
        raise ValueError(f"{name} = {_shown(value)} is not a number; valid: {valid}") from None


def _check_features(signature, features: Mapping[str, float]) -> dict[str, float]:
    """The features, each finite (and > 0 where log-scaled); ValueError naming the first that is not."""
    from mcgru.units import with_unit

    for feature in signature.features:
        value = features[feature.name]
        low = 0.0 if feature.scaling == "log" else -math.inf
        if not (math.isfinite(value) and value > low):
            valid = "a finite number > 0" if feature.scaling == "log" else "a finite number"
            raise ValueError(f"{with_unit(f'{feature.name} = {value!r}', feature.unit)} is not valid; valid: {valid}")
    return dict(features)


def given_structure(signature, given: Mapping[str, float], *,
                    spell: Callable[[Iterable[str]], str] = _names) -> Structure:
    """The structure as given, checked, nothing derived: by the simulator's inputs
    (``Structure(inputs, {})``, each a number within its bounds) or by the network's features
    (``Structure(None, features)``, each finite, > 0 where log-scaled); ValueError naming what
    was given and the two valid sets of names (written by ``spell``: keywords here, flags in
    the CLI) or the value that is not valid."""
    if not isinstance(given, Mapping):
        raise ValueError(f"a structure is a mapping of its inputs {spell(signature.input_names)} to numbers, "
                         f"got {type(given).__name__}")
    units = _units(signature)
    if set(given) == set(signature.input_names):
        values = {name: _number(name, given[name], units[name]) for name in signature.input_names}
        return Structure(signature.check_inputs(values), {})
    if set(given) == set(signature.feature_names):
        values = {name: _number(name, given[name], units[name]) for name in signature.feature_names}
        return Structure(None, _check_features(signature, values))
    features = "" if set(signature.feature_names) == set(signature.input_names) else (
        f" or by its features {spell(signature.feature_names)}")
    raise ValueError(f"the model takes a structure by its inputs {spell(signature.input_names)}{features}, "
                     f"got {spell(given)}")


def derive(signature, structures: Sequence[Structure], where: Sequence[str] | None = None) -> list[Structure]:
    """The structures with their features: those given by their inputs derived as the dataset
    derived them (`given_structure`'s), each distinct one once, under `DERIVE_LOCK`; ValueError
    (prefixed by its ``where``) where the simulator cannot derive one or derives a feature
    that is not finite."""
    from mcgru import simulate

    simulator, derived = simulate.get(signature.simulator), {}
    result = []
    for structure, prefix in zip(structures, where or [""] * len(structures)):
        if structure.inputs is None or structure.features:
            result.append(structure)
            continue
        key = tuple(structure.inputs[name] for name in signature.input_names)
        if key not in derived:
            derived[key] = _derive_one(signature, simulator, structure.inputs, prefix)
        result.append(Structure(structure.inputs, derived[key]))
    return result


def _derive_one(signature, simulator, inputs: dict[str, float], prefix: str) -> dict[str, float]:
    columns = {name: np.array([value]) for name, value in inputs.items()}
    try:
        with DERIVE_LOCK:
            row = simulator.features_of(columns, signature.model_options)[0]
    except RuntimeError as err:  # OpenSees: a model that does not converge under gravity
        raise ValueError(f"{prefix}the {signature.simulator} simulator cannot derive the features of "
                         f"{signature.label(inputs)}: {str(err).splitlines()[0] if str(err) else type(err).__name__}"
                         ) from None
    features = dict(zip(signature.feature_names, map(float, row)))
    try:
        return _check_features(signature, features)
    except ValueError as err:
        raise ValueError(f"{prefix}{signature.label(inputs)} derives to {err}") from None


def structure_of(signature, given: Mapping[str, float], *, spell: Callable[[Iterable[str]], str] = _names,
                 ranges: dict | None = None) -> Structure:
    """The `Structure` given by the simulator's inputs (the features derived as the dataset
    derived them, `derive`) or by the network's features; ValueError naming what was given and
    the two valid sets of names (written by ``spell``: keywords here, flags in the CLI), or
    the value that is not valid, otherwise. With the training ``ranges``, a structure beyond
    `EXTRAPOLATION_LIMIT` times them is refused too, its inputs before anything is derived."""
    structure = given_structure(signature, given, spell=spell)
    if ranges is not None:
        refuse_beyond(beyond_extrapolation(signature, ranges, structure))
    [structure] = derive(signature, [structure])
    if ranges is not None:
        refuse_beyond(beyond_extrapolation(signature, ranges, Structure(None, _derived_only(structure))))
    return structure


def _derived_only(structure: Structure) -> dict[str, float]:
    """The features of ``structure`` that are not among its inputs (derived from them)."""
    return {k: v for k, v in structure.features.items() if k not in (structure.inputs or {})}


def _limit(units: Mapping[str, str], name: str, value: float, span: Sequence[float]) -> str | None:
    """The line of a ``value`` beyond `extrapolation_range` of its training ``span``, None within it."""
    from mcgru.units import with_unit

    low, high = extrapolation_range(*span)
    if low <= value <= high:
        return None
    unit = units.get(name, "")
    return (f"{with_unit(f'{name} = {value:g}', unit)} lies beyond the limit of extrapolation; valid: "
            f"{with_unit(f'[{low:g}, {high:g}]', unit)}, {EXTRAPOLATION_LIMIT:g} times beyond the training range "
            f"{with_unit(f'[{span[0]:g}, {span[1]:g}]', unit)}")


def extrapolation_range(low: float, high: float) -> tuple[float, float]:
    """How far a quantity of training range [low, high] may be extrapolated (`EXTRAPOLATION_LIMIT`)."""
    if low > 0:
        return low / EXTRAPOLATION_LIMIT, high * EXTRAPOLATION_LIMIT
    width = (EXTRAPOLATION_LIMIT - 1) * max(high - low, abs(low), abs(high))
    return low - width, high + width


def _checked(ranges: dict, structure: Structure, pga: float | None) -> tuple[dict, dict]:
    """({name: value}, {name: its training [min, max]}) of what the range checks cover: the inputs
    of ``structure`` when given, its features not among them (derived), and ``pga`` (g) when given."""
    values = {**(structure.inputs or {}), **_derived_only(structure), **({"pga": pga} if pga is not None else {})}
    spans = {**ranges["inputs"], **ranges["features"], "pga": ranges["pga"]}
    return values, {name: spans[name] for name in values}


def beyond_extrapolation(signature, ranges: dict, structure: Structure, pga: float | None = None) -> list[str]:
    """What of ``structure`` (its inputs when given, its features not among them) and ``pga``
    (g, when given) lies beyond `extrapolation_range` of the training ``ranges``: one line each."""
    units, (values, spans) = _units(signature), _checked(ranges, structure, pga)
    return [line for name, value in values.items() for line in [_limit(units, name, value, spans[name])] if line]


def refuse_beyond(problems: Sequence[str], prefix: str = "") -> None:
    """ValueError of the first of ``problems`` (`beyond_extrapolation`), allowed or not."""
    if problems:
        raise ValueError(f"{prefix}{problems[0]} (refused even with extrapolation allowed)")


def out_of_range(signature, ranges: dict, structure: Structure, pga: float | None) -> list[str]:
    """What lies outside the training ``ranges`` (`SurrogateModule.ranges`): the inputs (when
    given), the features not among them, the PGA (g; None: not checked); one line each."""
    from mcgru.surrogate import checkpoints

    values, spans = _checked(ranges, structure, pga)
    return checkpoints.outside_training(spans, values, _units(signature))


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


@dataclasses.dataclass(frozen=True)
class Band:
    """The calibrated band of n predictions (`mcgru.evaluation.intervals`): at its nominal level
    it covers each step, each peak and the peak drift as often as on the validation structures.

    Attributes:
        level: the nominal level (0.9: the 90 % band).
        lower, upper: [n, T, R] the band of every step, in the responses' units.
        novelty: [n] the out-of-range score (1: as far from the training structures as they are
            from each other; the band widens past 1).
        peak_lower, peak_upper: [n, R] the band of each response's peak |x|.
        peak_drift_lower, peak_drift_upper: [n] the band of the peak drift (a ratio); NaN where
            it is unknown (no drifts, or a structure given by its features).
        exceedance_probability: [n] the probability that the peak drift passes the truncation
            drift; NaN where either is unknown.
        likely_exceeded: [n] the band's upper bound passes the truncation drift (how an
            exceedance is flagged so that a likely one is not missed); False where unknown.
    """

    level: float
    lower: np.ndarray
    upper: np.ndarray
    novelty: np.ndarray
    peak_lower: np.ndarray
    peak_upper: np.ndarray
    peak_drift_lower: np.ndarray
    peak_drift_upper: np.ndarray
    exceedance_probability: np.ndarray
    likely_exceeded: np.ndarray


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
           spell: Callable[[Iterable[str]], str] = _names, band: Band | None = None, index: int = 0) -> list[str]:
    """One line per response (peak |x| and residual, in its unit), and the drift's (in %); with
    the ``index``-th prediction's ``band``, each peak's band, the probability of passing the
    truncation drift and the out-of-range score."""
    from mcgru.evaluation.intervals import suffix

    level = f"{suffix(band.level)} % band" if band is not None else ""
    lines = [f"{r.name}: peak |x| {summary.peak[i]:.4g} {r.unit}"
             + (f" ({level} {band.peak_lower[index, i]:.4g}-{band.peak_upper[index, i]:.4g} {r.unit})" if band else "")
             + f", residual {summary.residual[i]:.4g} {r.unit}" for i, r in enumerate(signature.responses)]
    if band is not None:
        lines.append(f"out-of-range score {band.novelty[index]:.3g} (1: as far from the training structures as "
                     "they are from each other; the band widens past 1)")
    if not signature.drifts:
        return lines
    drifts = ", ".join(drift.label for drift in signature.drifts)
    if summary.peak_drift is None:
        return [*lines, f"drift: give the inputs ({spell(signature.input_names)}) to see {drifts}"]
    exceedance = "" if summary.exceeded is None else (
        f" ({'past' if summary.exceeded else 'within'} the truncation drift {100 * truncation_drift:.3g} %)")
    drift_band = "" if band is None else (
        f" ({level} {100 * band.peak_drift_lower[index]:.3g}-{100 * band.peak_drift_upper[index]:.3g} %)")
    lines.append(f"drift ({drifts}): peak {100 * summary.peak_drift:.3g} %{drift_band}, "
                 f"residual {100 * summary.residual_drift:.3g} %{exceedance}")
    if band is not None and truncation_drift is not None:
        lines.append(f"probability of passing the truncation drift {100 * truncation_drift:.3g} %: "
                     f"{band.exceedance_probability[index]:.2f}"
                     + (" (likely: the band's upper bound passes it)" if band.likely_exceeded[index] else ""))
    return lines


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


def _prefixed(where: str, function: Callable, *args):
    """``function(*args)``, its ValueError prefixed by ``where`` ("sample 3: ")."""
    try:
        return function(*args)
    except ValueError as err:
        raise ValueError(f"{where}{err}") from None


def _within(name: str, value: float, unit: str, low: float, high: float) -> float:
    """``value`` when finite and within [low, high] (its unit); else ValueError naming the
    value, the limit it passes and the valid range."""
    if math.isfinite(value) and low <= value <= high:
        return value
    state = ("is not finite" if not math.isfinite(value) else
             f"is above the limit {high:g} {unit}" if value > high else f"is below the limit {low:g} {unit}")
    raise ValueError(f"{name} = {value:g} {unit} {state}; valid: [{low:g}, {high:g}] {unit}")


def record_values(record) -> np.ndarray:
    """A record as given [N] (m/s²) as float64, checked before it is converted: ValueError
    (one line) unless it is a sequence of 2 to `MAX_RECORD_SAMPLES` finite numbers."""
    valid = f"valid: a 1-D array of 2 to {MAX_RECORD_SAMPLES} finite accelerations (m/s²)"
    try:
        n = len(record)
    except TypeError:
        raise ValueError(f"ground_acceleration = {_shown(record)} is not a record; {valid}") from None
    if not 2 <= n <= MAX_RECORD_SAMPLES:
        limit = f"above the limit {MAX_RECORD_SAMPLES}" if n > MAX_RECORD_SAMPLES else "below the limit 2"
        raise ValueError(f"ground_acceleration has {n} samples, {limit}; {valid}")
    try:
        values = np.asarray(record, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"ground_acceleration holds values that are not numbers; {valid}") from None
    if values.ndim != 1:
        raise ValueError(f"ground_acceleration has the shape {list(values.shape)}; {valid}")
    bad = np.flatnonzero(~np.isfinite(values))
    if bad.size:
        raise ValueError(f"ground_acceleration[{bad[0]}] = {values[bad[0]]} is not finite ({bad.size} of {n} "
                         f"samples are not); {valid}")
    return values


def record_within_limits(record, dt) -> tuple[np.ndarray, float]:
    """A record as given [N] (m/s²) and its step ``dt`` (s), checked before any resampling:
    (its values, float64 [N]; dt). ValueError (one line: the value, the limit, the valid range)
    unless dt is a number in [`MIN_DT_S`, `MAX_DT_S`] and the record holds 2 to
    `MAX_RECORD_SAMPLES` finite values lasting at most `MAX_DURATION_S`."""
    step = _within("dt", _number("dt", dt, "s"), "s", MIN_DT_S, MAX_DT_S)
    values = record_values(record)
    duration = len(values) * step
    if duration > MAX_DURATION_S:
        raise ValueError(f"the record lasts {len(values)} x {step:g} s = {duration:g} s, above the limit "
                         f"{MAX_DURATION_S:g} s; valid: up to {MAX_DURATION_S:g} s")
    return values, step


def _shown(value) -> str:
    text = repr(value)
    return text if len(text) <= 40 else f"{text[:40]}..."


def _check_count(ground_accelerations, structures, label: str) -> int:
    """The number n of (record, structure) pairs: ValueError unless 1 <= n <= `MAX_ROWS` and
    there are as many structures as records."""
    try:
        n, m = len(ground_accelerations), len(structures)
    except TypeError:
        raise ValueError("give the records and the structures as sequences, one structure per record") from None
    if not 1 <= n <= MAX_ROWS:
        state = f"{n} {label}s are above the limit {MAX_ROWS}" if n else f"no {label}s"
        raise ValueError(f"{state}; valid: 1 to {MAX_ROWS} {label}s per call (split more into several)")
    if n != m:
        raise ValueError(f"{n} records but {m} structures: give one structure per record")
    return n


def _steps_of(dt, n: int) -> list:
    """``dt`` (s) as one step per record: one for all, or one each (ValueError if not n)."""
    try:
        steps = [dt] * n if np.ndim(dt) == 0 else list(dt)
    except (TypeError, ValueError):
        raise ValueError(f"dt = {_shown(dt)} is neither a step (s) nor one per record") from None
    if len(steps) != n:
        raise ValueError(f"{n} records but {len(steps)} steps dt: give one step, or one per record")
    return steps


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
        """`structure_of` the model's signature, refused beyond `EXTRAPOLATION_LIMIT` times its
        training ranges."""
        return structure_of(self.signature, given, ranges=self.ranges, **options)

    def problems(self, structure: Structure, pga: float | None) -> list[str]:
        """`out_of_range` of the model's training ranges."""
        return out_of_range(self.signature, self.ranges, structure, pga)

    def responses(self, ground_accelerations: np.ndarray, structures: Sequence[Structure]) -> np.ndarray:
        """Responses [n, T, R] (their units) under ground accelerations [n, T] (m/s², at `dt`),
        unchecked: what `predict_many` runs after its checks; ValueError naming the pairs whose
        responses are not finite (inputs the network cannot follow)."""
        from mcgru.evaluation import predict

        features = np.array([[s.features[name] for name in self.signature.feature_names] for s in structures])
        responses = predict(self.module, ground_accelerations, features.reshape(len(structures), -1),
                            accelerator="cpu")
        bad = np.flatnonzero(~np.isfinite(responses.reshape(len(structures), -1)).all(axis=1))
        if bad.size:
            raise ValueError(f"the network's responses of pair(s) {', '.join(map(str, bad[:10]))} (from 0) are not "
                             f"finite: their records or structures lie too far from the training data")
        return responses

    @property
    def calibrated(self) -> bool:
        """The model carries a calibrated band (every training since mcgru 0.?; `band`)."""
        return self.module.calibration is not None

    def band(self, responses: np.ndarray, structures: Sequence[Structure], pgas: Sequence[float],
             level: float | None = None) -> Band:
        """The calibrated `Band` of responses [n, T, R] (`responses`) of ``structures`` under
        records of PGAs ``pgas`` (g), at ``level`` (default: the one the run was scored at).

        Raises:
            ValueError: the model has no calibration (trained before bands existed: train it
                again), or ``level`` lies outside (0, 1).
        """
        import torch

        from mcgru.evaluation.intervals import check_level

        calibration = self.module.calibration
        if calibration is None:
            raise ValueError(f"{self.source or 'this model'} carries no calibrated band (it was trained before "
                             "mcgru calibrated one): train it again to get bands")
        level = calibration.level if level is None else check_level(level)
        features = np.array([[s.features[name] for name in self.signature.feature_names] for s in structures])
        normalised = self.module.scalers.normalize("structure", torch.as_tensor(features, dtype=torch.float32))
        inputs = np.array([[(s.inputs or {}).get(name, np.nan) for name in self.signature.input_names]
                           for s in structures], dtype=np.float64)  # NaN: given by its features
        novelty = calibration.novelty(normalised.numpy(), np.asarray(pgas, dtype=np.float64), inputs)
        lower, upper = calibration.band(responses, novelty, level)
        peak_lower, peak_upper = calibration.peak_band(np.abs(responses).max(axis=1), novelty, level)
        drift = np.array([np.nan if (d := summarize(self.signature, r, s, self.dt, None).peak_drift) is None else d
                          for r, s in zip(responses, structures)])
        drift_lower, drift_upper = calibration.peak_band(drift, novelty, level, kind="drift")
        threshold = self.truncation_drift
        probability = (np.full(len(drift), np.nan) if threshold is None
                       else np.where(np.isnan(drift), np.nan,
                                     calibration.exceedance_probability(np.nan_to_num(drift), threshold, novelty)))
        likely = (drift_upper > threshold) if threshold is not None else np.zeros(len(drift), dtype=bool)
        return Band(level, lower, upper, novelty, peak_lower, peak_upper, drift_lower, drift_upper, probability,
                    np.nan_to_num(likely, nan=False).astype(bool))

    def predict_band(self, ground_accelerations, dt: float, structures: Sequence[Mapping[str, float]], *,
                     level: float | None = None, allow_extrapolation: bool = False) -> tuple[np.ndarray, Band]:
        """`predict_many`'s responses [n, T', R] and their calibrated `Band` at ``level``."""
        from mcgru.evaluation.intervals import check_level
        from mcgru.units import G

        level = None if level is None else check_level(level)  # before any work
        records, checked, responses = self._predicted(ground_accelerations, dt, structures, allow_extrapolation)
        pgas = [float(np.abs(record).max()) / G for record in records]
        return responses, self.band(responses, checked, pgas, level)

    def at_model_step(self, ground_acceleration, dt: float) -> np.ndarray:
        """A record [T] (m/s²) at step ``dt`` (s) at the model's step `dt`: [T * dt / self.dt]."""
        from mcgru.data.groundmotions import resample

        return resample(ground_acceleration, dt, self.dt)

    def check_record(self, record, dt) -> tuple[np.ndarray, float, int]:
        """A record as given [N] (m/s²) at step ``dt`` (s), checked before anything is done with
        it (`record_within_limits`, and a step that resamples to the model's): (its values,
        float64 [N]; dt; its length at the model's step). ValueError (one line: the value, the
        limit, the valid range) otherwise."""
        from mcgru.data.groundmotions import MAX_RATIO_DENOMINATOR, resampling_ratio

        values, step = record_within_limits(record, dt)
        try:
            ratio = resampling_ratio(step, self.dt)
        except ValueError:
            raise ValueError(f"dt = {step!r} s does not resample to the model's {self.dt:g} s: their ratio is not a "
                             f"fraction of integers up to {MAX_RATIO_DENOMINATOR}; valid: a step such as 0.005, "
                             f"0.01 or 0.025 s") from None
        return values, step, -(-len(values) * ratio.numerator // ratio.denominator)  # resample_poly's length

    def predict(self, ground_acceleration, dt: float, *, allow_extrapolation: bool = False,
                **structure: float) -> np.ndarray:
        """Responses [T', R] (`signature.responses`, in their units) of a structure under a record.

        Args:
            ground_acceleration: [T] m/s², as recorded (not windowed nor scaled here; its PGA is
                its peak |value| / g); 2 to `MAX_RECORD_SAMPLES` finite values, lasting at most
                `MAX_DURATION_S`.
            dt: its step (s), in [`MIN_DT_S`, `MAX_DT_S`]; another step than `dt` is resampled
                to it first, so the responses come at the model's step: T' = T * dt / self.dt steps.
            allow_extrapolation: predict outside the training ranges too, with an
                `ExtrapolationWarning` per problem (else ValueError naming each), up to
                `EXTRAPOLATION_LIMIT` times beyond them.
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
            ground_accelerations: [n, T] m/s² (n records of one length), at step ``dt`` (s);
                1 to `MAX_ROWS` of them, `MAX_REQUEST_STEPS` at the model's step in all.
            dt: their step (s); another step than `dt` is resampled to it first (`at_model_step`).
            structures: n mappings, each as the keywords of `predict`.
            allow_extrapolation: predict outside the training ranges too, with an
                `ExtrapolationWarning` per problem (else ValueError naming each).

        Every pair is checked before any is predicted (`prepare`).
        """
        return self._predicted(ground_accelerations, dt, structures, allow_extrapolation)[2]

    def _predicted(self, ground_accelerations, dt, structures, allow_extrapolation: bool):
        """`predict_many`'s work: (the records at the model's step, their `Structure`, the responses [n, T', R])."""
        records, checked = self.prepare(ground_accelerations, dt, structures, allow_extrapolation=allow_extrapolation)
        if len({len(record) for record in records}) > 1:
            raise ValueError(f"the records differ in length ({sorted({len(r) for r in records})} steps at "
                             f"{self.dt} s): give records of one length")
        return records, checked, self.responses(np.stack(records), checked)

    def prepare(self, ground_accelerations, dt: float | Sequence[float], structures: Sequence[Mapping[str, float]],
                *, allow_extrapolation: bool = False, hint: str = EXTRAPOLATION_HINT,
                label: str = "sample") -> tuple[list[np.ndarray], list[Structure]]:
        """The n records at the model's step [T_i] (m/s²) and n `Structure`, every pair checked
        before any record is resampled or any feature derived: their number, steps and records
        (`check_record`, `MAX_ROWS`, `MAX_REQUEST_STEPS`), the structures as given
        (`given_structure`), their inputs (or features) and PGAs against the training ranges;
        then the features derived (`derive`) against them. ValueError listing the pairs outside
        the ranges ("<label> i", counted from 0) unless ``allow_extrapolation`` (then an
        `ExtrapolationWarning` each), and naming the first pair beyond `EXTRAPOLATION_LIMIT`
        or any limit even then. ``dt``: one step (s) for all records, or one each."""
        from mcgru.units import G

        n = _check_count(ground_accelerations, structures, label)
        where = [f"{label} {i}: " if n > 1 else "" for i in range(n)]
        checked = [_prefixed(w, self.check_record, record, step)
                   for record, step, w in zip(ground_accelerations, _steps_of(dt, n), where)]
        total = sum(length for _, _, length in checked)
        if total > MAX_REQUEST_STEPS:
            raise ValueError(f"the records come to {total} steps at the model's {self.dt:g} s, above the limit "
                             f"{MAX_REQUEST_STEPS}; valid: up to {MAX_REQUEST_STEPS} steps per call (split them)")
        given = [_prefixed(w, given_structure, self.signature, s) for s, w in zip(structures, where)]
        pgas = [float(np.abs(values).max()) / G for values, _, _ in checked]
        self._check_ranges(given, pgas, where, allow_extrapolation, hint)
        full = derive(self.signature, given, where)
        self._check_ranges([Structure(None, _derived_only(s)) for s in full], [None] * n, where,
                           allow_extrapolation, hint)
        return [self.at_model_step(values, step) for values, step, _ in checked], full

    def _check_ranges(self, structures: Sequence[Structure], pgas: Sequence[float | None], where: Sequence[str],
                      allow_extrapolation: bool, hint: str) -> None:
        """Refuse the first pair beyond `EXTRAPOLATION_LIMIT`; then those outside the training
        ranges (`refuse_outside`), or warn of each when ``allow_extrapolation``."""
        for structure, pga, prefix in zip(structures, pgas, where):
            refuse_beyond(beyond_extrapolation(self.signature, self.ranges, structure, pga), prefix)
        labels = [w.removesuffix(": ") for w in where] if len(where) > 1 else None
        problems = [self.problems(s, pga) for s, pga in zip(structures, pgas)]
        for line in refuse_outside(problems, allow_extrapolation=allow_extrapolation, hint=hint, labels=labels):
            warnings.warn(f"extrapolating: {line}", ExtrapolationWarning, stacklevel=4)


def load(run_id_or_checkpoint: str | Path, tracking_uri: str | None = None) -> Predictor:
    """The `Predictor` of a checkpoint file (``best.pt``, a run's Lightning ``.ckpt``) or of an
    MLflow run id (its ``checkpoint/best.pt`` in the store of ``tracking_uri``, default: the
    configured one); ValueError naming the file or the store searched otherwise."""
    from mcgru.tracking import checkpoint_source

    path, run_id, _ = checkpoint_source(str(run_id_or_checkpoint), tracking_uri)
    predictor = Predictor.from_checkpoint(path)
    predictor.source = run_id or str(path)
    return predictor
