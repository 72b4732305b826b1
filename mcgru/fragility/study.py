"""A multiple-stripe analysis of structures, by the surrogate and by its simulator.

Every record of a set is scaled to every stripe (a PGA, g) and run on every structure: the
surrogate predicts them in batches (`surrogate_peaks`); the case's simulator analyses them in
worker processes through `mcgru.simulate.runner` (its pool, time limits, or a Dask cluster:
`simulator_peaks`). Each side gives the peak drift [S, J, M] of S structures under J records at
M stripes, the simulator's NaN where an analysis failed or timed out (left out of the counts);
`counts` turns them into how many analyses passed each damage state at each stripe, which
`mcgru.fragility.fit` fits.
"""

from __future__ import annotations

import dataclasses
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

RECORD_SETS = ("farfield", "nearfield", "nearfield_pulse", "nearfield_no_pulse")
"""The prepared record sets ``--records`` names (`mcgru.data.cases.GROUND_MOTION_SETS`); else a folder of .AT2 files."""


@dataclasses.dataclass(frozen=True)
class State:
    """A damage state: passed when the peak drift (a ratio) exceeds ``drift``; ``source`` cites it."""

    name: str
    drift: float
    source: str


def damage_states(case: str) -> tuple[State, ...]:
    """The damage states the case declares (``damage_states`` of configs/cases/<case>.yaml);
    ValueError naming the cases that declare some otherwise."""
    from mcgru.data import cases

    states = cases.load_case(case).get("damage_states")
    if not states:
        declaring = [c for c in cases.CASES if _declares(c)]
        raise ValueError(f"case {case} declares no damage_states (configs/cases/{case}.yaml); cases that do: "
                         f"{', '.join(declaring) or '(none)'}")
    return tuple(State(str(s["name"]), float(s["drift"]), str(s["source"])) for s in states)


def _declares(case: str) -> bool:
    from mcgru.data import cases

    try:
        return bool(cases.load_case(case).get("damage_states"))
    except ValueError:
        return False


@dataclasses.dataclass(frozen=True)
class Records:
    """Records at PGA 1 g: their ids (set ids or file names) and accelerations [J, T] (m/s², at
    `mcgru.data.groundmotions.DT`)."""

    ids: tuple[str, ...]
    acceleration: np.ndarray


def check_records(source: str) -> list[Path] | None:
    """The .AT2 files of a folder ``source`` (None for a record set of `RECORD_SETS`); ValueError
    naming the valid choices for anything else."""
    if source in RECORD_SETS:
        return None
    folder = Path(source)
    if not folder.is_dir():
        raise ValueError(f"--records {source!r} is neither a record set ({', '.join(RECORD_SETS)}) nor a folder")
    files = sorted(p for p in folder.iterdir() if p.suffix.lower() == ".at2")
    if not files:
        raise ValueError(f"--records {source}: no .AT2 file in it")
    return files


def load_records(source: str) -> Records:
    """The records of a set of `RECORD_SETS` (prepared, `mcgru.data.groundmotions.load_set`)
    or of every .AT2 file of a folder (read and prepared as `mcgru predict` does)."""
    from mcgru.data import cases, groundmotions

    files = check_records(source)
    if files is None:
        sets = [groundmotions.load_set(name) for name in cases.record_sets(source)]
        return Records(tuple(i for s in sets for i in s.ids), np.concatenate([s.acceleration for s in sets]))
    return Records(tuple(p.name for p in files), np.stack([_prepared(p) for p in files]))


def _prepared(path: Path) -> np.ndarray:
    from mcgru.data import groundmotions
    from mcgru.prediction.predictor import record_within_limits

    acceleration, dt, _ = groundmotions.read_at2(path)
    try:
        record_within_limits(acceleration, dt)
    except ValueError as err:
        raise ValueError(f"{path}: {err}") from None
    return groundmotions.prepare_record(acceleration, dt)


@dataclasses.dataclass
class Peaks:
    """Peak drifts [S, J, M] of S structures under J records at M stripes; the surrogate's with
    the calibrated band's bounds and out-of-range scores (None without a calibration); the
    seconds the side took."""

    drift: np.ndarray
    lower: np.ndarray | None = None
    upper: np.ndarray | None = None
    novelty: np.ndarray | None = None
    seconds: float = 0.0


def cells(n_structures: int, n_records: int, n_stripes: int) -> np.ndarray:
    """[S * J * M, 3] (structure, record, stripe) of every analysis, in the order of a [S, J, M] array."""
    grid = np.meshgrid(np.arange(n_structures), np.arange(n_records), np.arange(n_stripes), indexing="ij")
    return np.stack([g.ravel() for g in grid], axis=1)


def peak_drifts(signature, responses: np.ndarray, lengths: dict[str, np.ndarray]) -> np.ndarray:
    """[n] the largest |drift| of responses [n, T, R] (NaN steps left out; NaN for an all-NaN history)."""
    drifts = np.abs(signature.drift_histories(responses, lengths))  # [n, T, D]
    flat = drifts.reshape(len(drifts), -1)
    valid = np.isfinite(flat).any(axis=1)
    return np.where(valid, np.nanmax(np.where(np.isfinite(flat), flat, -np.inf), axis=1), np.nan)


def surrogate_peaks(predictor, structures: Sequence, records: Records, stripes: Sequence[float], *,
                    level: float | None = None, batch: int = 1000) -> Peaks:
    """The surrogate's `Peaks` of `mcgru.prediction.Structure` s (given by their inputs) under
    ``records`` at ``stripes`` (g), predicted ``batch`` analyses at a time; with the calibrated
    band at ``level`` where the model carries one."""
    signature = predictor.signature
    grid = cells(len(structures), len(records.ids), len(stripes))
    shape = (len(structures), len(records.ids), len(stripes))
    drift, lower, upper, novelty = (np.full(len(grid), np.nan) for _ in range(4))
    for start in range(0, len(grid), batch):
        part = grid[start:start + batch]
        chosen = [structures[s] for s in part[:, 0]]
        ground = records.acceleration[part[:, 1]] * np.asarray(stripes)[part[:, 2], None]  # [n, T] m/s²
        responses = predictor.responses(ground, chosen)  # [n, T, R]
        lengths = {d.length: np.array([s.inputs[d.length] for s in chosen]) for d in signature.drifts}
        rows = slice(start, start + len(part))
        drift[rows] = peak_drifts(signature, responses, lengths)
        if predictor.calibrated:
            band = predictor.band(responses, chosen, [stripes[m] for m in part[:, 2]], level)
            lower[rows], upper[rows], novelty[rows] = band.peak_drift_lower, band.peak_drift_upper, band.novelty
    if not predictor.calibrated:
        return Peaks(drift.reshape(shape))
    return Peaks(drift.reshape(shape), lower.reshape(shape), upper.reshape(shape), novelty.reshape(shape))


def simulator_peaks(case: str, signature, inputs: Sequence[dict], records: Records, stripes: Sequence[float], *,
                    scheduler=None, progress: bool = True) -> tuple[Peaks, dict[str, int]]:
    """The simulator's `Peaks` of structures given by their ``inputs`` under ``records`` at
    ``stripes`` (g): every analysis through the case's simulator (`mcgru.simulate.runner`: its
    pool and time limits, or ``scheduler``'s Dask cluster), a progress bar as they complete;
    and how many analyses ended in each status ("ok", "collapsed", "failed", "timeout")."""
    from tqdm.auto import tqdm

    from mcgru import simulate
    from mcgru.data import cases

    simulator = simulate.get(cases.simulator_name(case))
    grid = cells(len(inputs), len(records.ids), len(stripes))
    ground = records.acceleration[grid[:, 1]] * np.asarray(stripes)[grid[:, 2], None]  # [N, T] m/s²
    columns = {name: np.array([inputs[s][name] for s in grid[:, 0]]) for name in simulator.input_names}
    where = {"scheduler": scheduler} if scheduler is not None and simulator.distributed else {}
    from mcgru.data.groundmotions import DT

    drift, statuses = np.full(len(grid), np.nan), {}
    started = time.perf_counter()
    bar = tqdm(total=len(grid), desc=f"simulating {case} fragility", unit="analysis", disable=not progress,
               file=sys.stderr)
    try:
        for row, responses, status, _ in simulator.simulate_iter(ground, DT, **columns,
                                                                 **cases.simulator_options(case), **where):
            statuses[status] = statuses.get(status, 0) + 1
            if status in ("ok", "collapsed"):
                history = simulator.as_responses(responses, status, ground.shape[1])[None]  # [1, T, R]
                lengths = {d.length: np.array([columns[d.length][row]]) for d in signature.drifts}
                drift[row] = peak_drifts(signature, history, lengths)[0]
            bar.update(1)
    finally:
        bar.close()
    shape = (len(inputs), len(records.ids), len(stripes))
    return Peaks(drift.reshape(shape), seconds=time.perf_counter() - started), statuses


def counts(drift: np.ndarray, thresholds: Sequence[float]) -> tuple[np.ndarray, np.ndarray]:
    """(analyses [S, M], passed [S, K, M]) of peak drifts [S, J, M]: per stripe the analyses with
    a peak drift (not NaN), and how many of them exceed each of K thresholds."""
    valid = np.isfinite(drift)
    passed = np.stack([(np.where(valid, drift, -np.inf) > t).sum(axis=1) for t in thresholds], axis=1)
    return valid.sum(axis=1), passed


def damage_levels(drift: np.ndarray, thresholds: Sequence[float]) -> np.ndarray:
    """The damage state of each peak drift: how many of the (rising) thresholds it exceeds, -1 for NaN."""
    levels = (np.nan_to_num(drift, nan=-np.inf)[..., None] > np.asarray(thresholds)).sum(axis=-1)
    return np.where(np.isfinite(drift), levels, -1)


def agreement(surrogate: np.ndarray, simulator: np.ndarray, thresholds: Sequence[float]) -> np.ndarray:
    """[S] the fraction of each structure's analyses (those with a peak drift on both sides)
    whose damage state the surrogate got right; NaN where none has one on both."""
    a, b = damage_levels(surrogate, thresholds), damage_levels(simulator, thresholds)
    both = (a >= 0) & (b >= 0)
    same = ((a == b) & both).reshape(len(a), -1).sum(axis=1)
    total = both.reshape(len(a), -1).sum(axis=1)
    return np.where(total > 0, same / np.maximum(total, 1), np.nan)
