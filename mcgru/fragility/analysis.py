"""`mcgru fragility` as a function: a trained run, structures, records and stripes in; the curves
(or, at one stripe, each damage state's probability per structure), the simulator's check and
the costs out (`Result`), which `mcgru.fragility.report` writes and logs.

Order: what can be refused is refused before any work that costs (the checkpoint is read first:
the case, its damage states and the trained ranges come with it); then the surrogate's side,
timed from the checkpoint's reading (loading included) to its last prediction; then the
simulator's, timed from its first analysis to its last.
"""

from __future__ import annotations

import dataclasses
import time
import warnings
from collections.abc import Sequence

import numpy as np

from mcgru.fragility import fit, study

ALLOW_HINT = "pass --allow-extrapolation"
DEFAULT_STRIPES = 6
"""Stripes when none are given: this many, evenly spaced over the trained PGA range."""
CALIBRATION_BATCH = 2000
"""Analyses whose calibrated probabilities are computed at once (each against every kept quantile)."""


@dataclasses.dataclass(frozen=True)
class Target:
    """A structure asked for: its ``name`` (a table id such as test/1, a CSV row, "given") and
    inputs; ``listed``: one of the run's own dataset's structures, which is analysed and reported
    apart when it lies beyond the training ranges rather than refused."""

    name: str
    given: dict[str, float]
    listed: bool = False


@dataclasses.dataclass(frozen=True)
class Request:
    """What `run` is asked: the model (a run id or a checkpoint file, and its store), the
    structures (``targets``, or the run's test structures, or its dataset's structures by
    ``names``), the records (a set of `mcgru.fragility.study.RECORD_SETS` or a folder of .AT2
    files), the stripes (g; None: `DEFAULT_STRIPES` over the trained range), the band's level,
    and whether to check against the simulator (on ``scheduler``'s Dask cluster, or a local pool)."""

    source: str
    tracking_uri: str | None = None
    targets: tuple[Target, ...] = ()
    test_structures: bool = False
    names: tuple[str, ...] = ()
    records: str = "farfield"
    stripes: tuple[float, ...] | None = None
    level: float | None = None
    check: bool = False
    allow_extrapolation: bool = False
    scheduler: str | None = None
    progress: bool = True


@dataclasses.dataclass
class Result:
    """A fragility study: per structure (`targets`, their `in_range`) and damage state the
    surrogate's `fit.Curve` and the curves of its band's lower and upper peak drifts; with the
    check the simulator's curves, the analyses' agreement and statuses; the stripes' counts;
    the costs (s)."""

    case: str
    model_run_id: str | None
    source: str
    states: tuple[study.State, ...]
    stripes: tuple[float, ...]
    records: study.Records
    targets: list[Target]
    in_range: list[bool]
    surrogate: study.Peaks
    level: float | None
    calibrated: np.ndarray | None  # [S, K, M] mean calibrated probability of passing each state
    simulator: study.Peaks | None = None
    statuses: dict[str, int] = dataclasses.field(default_factory=dict)
    seconds_loading: float = 0.0
    warnings: list[str] = dataclasses.field(default_factory=list)

    @property
    def thresholds(self) -> list[float]:
        return [state.drift for state in self.states]

    def curves(self, drift: np.ndarray | None) -> list[list[fit.Curve]] | None:
        """[S][K] the curve of each structure and state fitted to peak drifts [S, J, M] (None: None)."""
        if drift is None:
            return None
        analyses, passed = study.counts(drift, self.thresholds)
        return [[fit.fit(self.stripes, analyses[s], passed[s, k]) for k in range(len(self.states))]
                for s in range(len(drift))]

    def agreement(self) -> np.ndarray | None:
        """[S] the fraction of analyses in the same damage state on both sides (None without the check)."""
        return None if self.simulator is None else study.agreement(self.surrogate.drift, self.simulator.drift,
                                                                     self.thresholds)


def check_stripes(stripes: Sequence[float] | None) -> tuple[float, ...] | None:
    """The stripes (g) rising, each finite > 0 and given once; ValueError in one line otherwise."""
    if stripes is None:
        return None
    bad = [s for s in stripes if not (np.isfinite(s) and s > 0)]
    if bad:
        raise ValueError(f"--stripes {bad[0]!r} is not valid: a stripe is a PGA in g, a finite number > 0")
    if len(set(stripes)) != len(stripes):
        raise ValueError(f"--stripes lists a PGA twice: {' '.join(f'{s:g}' for s in stripes)}")
    return tuple(sorted(float(s) for s in stripes))


def stripes_of(predictor, stripes: tuple[float, ...] | None,
               allow_extrapolation: bool) -> tuple[tuple[float, ...], list[str]]:
    """The stripes to analyse and the warnings of those outside the trained PGA range: those
    given, each inside it unless ``allow_extrapolation`` (ValueError in one line naming them and
    the range), or `DEFAULT_STRIPES` spread over that range."""
    from mcgru.prediction import Structure
    from mcgru.prediction.predictor import beyond_extrapolation, refuse_beyond

    low, high = predictor.ranges["pga"]
    if stripes is None:
        if not high > low:
            raise ValueError(f"the model was trained at one PGA ({low:g} g): give --stripes (at least two)")
        return tuple(float(f"{x:.6g}") for x in np.linspace(low, high, DEFAULT_STRIPES)), []
    outside = [s for s in stripes if not low <= s <= high]
    for s in outside:
        beyond = beyond_extrapolation(predictor.signature, predictor.ranges, Structure(None, {}), s)
        refuse_beyond(beyond, "--stripes: ")
    if outside and not allow_extrapolation:
        raise ValueError(f"--stripes {' '.join(f'{s:g}' for s in outside)} g lie outside the trained PGA range "
                         f"[{low:g}, {high:g}] g (the model was not trained there; {ALLOW_HINT} to analyse anyway)")
    return stripes, [f"extrapolating: the stripe {s:g} g lies outside the trained PGA range [{low:g}, {high:g}] g"
                     for s in outside]


def dataset_targets(predictor, test_structures: bool, names: Sequence[str]) -> list[Target]:
    """The run's test structures, or its dataset's structures by name (test/1, train/7): ValueError
    naming the valid names for one it does not hold."""
    from mcgru.data import cases

    preset = predictor.module.hparams.config["data"]["preset"]
    spec = cases.resolve(predictor.case, preset)
    entries = {entry["id"]: entry for entry in spec.structures}
    if test_structures:
        chosen = [spec.structures[i]["id"] for i in spec.splits["test"]["structures"]]
    else:
        unknown = [name for name in names if name not in entries]
        if unknown:
            raise ValueError(f"--structure {unknown[0]!r} is not a structure of the run's dataset ({predictor.case} "
                             f"{preset}); valid: {', '.join(entries)}")
        chosen = list(names)
    return [Target(name, {k: v for k, v in entries[name].items() if k != "id"}, listed=True) for name in chosen]


def structures_of(predictor, targets: Sequence[Target], allow_extrapolation: bool
                  ) -> tuple[list, list[bool], list[str]]:
    """(`mcgru.prediction.Structure` of each target, whether it lies inside the training ranges,
    the warnings of those outside them):
    each given by the simulator's inputs (the drift needs its lengths), refused beyond the limit of
    extrapolation, and, unless it is one of the run's own structures (``listed``, reported apart),
    outside the training ranges without ``allow_extrapolation``."""
    from mcgru.prediction import refuse_outside

    names = ", ".join(predictor.signature.input_names)
    structures, inside, problems = [], [], []
    for target in targets:
        if set(target.given) != set(predictor.signature.input_names):
            raise ValueError(f"{target.name}: a fragility takes a structure by its inputs ({names}): its drift "
                             f"needs them; got {', '.join(target.given) or '(none)'}")
        try:
            structure = predictor.structure(target.given)
        except ValueError as err:
            raise ValueError(f"{target.name}: {err}") from None
        found = predictor.problems(structure, None)
        structures.append(structure)
        inside.append(not found)
        problems.append([] if target.listed else found)
    warned = refuse_outside(problems, allow_extrapolation=allow_extrapolation, hint=ALLOW_HINT,
                            labels=[t.name for t in targets])
    apart = [f"{t.name} lies outside the training ranges: reported apart" for t, i in zip(targets, inside)
             if t.listed and not i]
    return structures, inside, [*(f"extrapolating: {line}" for line in warned), *apart]


def calibrated_probability(predictor, peaks: study.Peaks, thresholds: Sequence[float]) -> np.ndarray | None:
    """[S, K, M] the mean over the records of each analysis' calibrated probability of passing
    each threshold (`mcgru.evaluation.intervals.Calibration.exceedance_probability`); None
    without a calibration."""
    calibration = predictor.module.calibration
    if calibration is None or peaks.novelty is None:
        return None
    drift, novelty = peaks.drift.ravel(), peaks.novelty.ravel()
    per = np.full((len(thresholds), len(drift)), np.nan)
    for start in range(0, len(drift), CALIBRATION_BATCH):  # [n, quantiles] at a time
        rows = slice(start, start + CALIBRATION_BATCH)
        for k, threshold in enumerate(thresholds):
            per[k, rows] = calibration.exceedance_probability(np.nan_to_num(drift[rows]), threshold, novelty[rows])
    per[:, ~np.isfinite(drift)] = np.nan
    with warnings.catch_warnings():  # a structure without any finite peak drift: NaN
        warnings.simplefilter("ignore", RuntimeWarning)
        return np.stack([np.nanmean(p.reshape(peaks.drift.shape), axis=1) for p in per], axis=1)


def calibrate_if_missing(predictor) -> tuple[float, list[str]]:
    """Give a model trained before bands existed its band, calibrated on its validation structures
    as `mcgru evaluate` does (its dataset built or found); (the seconds it took, a warning line)."""
    if predictor.calibrated:
        return 0.0, []
    from mcgru.config import validate
    from mcgru.training import calibrated_band

    started = time.perf_counter()
    predictor.module.calibration = calibrated_band(predictor.module, validate(predictor.module.hparams.config),
                                                   accelerator="cpu")
    seconds = time.perf_counter() - started
    return seconds, [f"{predictor.source} carries no calibrated band (trained before bands existed): calibrated on "
                     f"its validation structures now, in {seconds:.1f} s (not counted in the surrogate's time)"]


def run(request: Request) -> Result:
    """The fragility study of ``request`` (the module docstring gives the order of the work)."""
    stripes = check_stripes(request.stripes)
    study.check_records(request.records)
    started = time.perf_counter()  # the surrogate's side: its imports (torch) and loading included
    from mcgru.prediction import Predictor
    from mcgru.tracking import checkpoint_source

    path, run_id, _ = checkpoint_source(request.source, request.tracking_uri)
    predictor = Predictor.from_checkpoint(path)
    predictor.source = run_id or str(path)
    loading = time.perf_counter() - started
    if not predictor.signature.drifts:
        raise ValueError(f"case {predictor.case} declares no drift: a fragility needs a peak drift")
    states = study.damage_states(predictor.case)
    calibrating, calibrated_now = calibrate_if_missing(predictor)
    started += calibrating  # a one-off of the model, not of the study: not the surrogate's cost
    stripes, warned = stripes_of(predictor, stripes, request.allow_extrapolation)
    targets = list(request.targets) or dataset_targets(predictor, request.test_structures, request.names)
    structures, inside, outside = structures_of(predictor, targets, request.allow_extrapolation)
    records = study.load_records(request.records)
    level = (predictor.module.calibration.level if request.level is None else request.level
             ) if predictor.calibrated else None
    surrogate = study.surrogate_peaks(predictor, structures, records, stripes, level=level)
    calibrated = calibrated_probability(predictor, surrogate, [s.drift for s in states])
    surrogate.seconds = time.perf_counter() - started
    result = Result(predictor.case, run_id, str(request.source), states, stripes, records, targets, inside,
                    surrogate, level, calibrated, seconds_loading=loading,
                    warnings=[*calibrated_now, *warned, *outside])
    if request.check:
        result.simulator, result.statuses = study.simulator_peaks(
            predictor.case, predictor.signature, [s.inputs for s in structures], records, stripes,
            scheduler=request.scheduler, progress=request.progress)
    return result
