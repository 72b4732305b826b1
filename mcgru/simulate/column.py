"""Case 3 (paper Section 3.3): the Ang et al. (1981) No. 3 RC cantilever column in OpenSees.

The model (fibre section, Mander-confined core, Steel02 bars, one force-based element, P-Delta,
gravity first, 5 % Rayleigh damping) is described in `mcgru.simulate._column_model` and
docs/column.md. This module is the public, batch interface:

* `properties(height, axial_ratio)` -> (mass kg, initial lateral stiffness N/m, frequency Hz),
  and `features` of many columns -> [n, 2] (mass, stiffness): what the network is fed;
* `simulate(ground_acceleration [n, T], dt, height [n], axial_ratio [n])` -> `ColumnResult`;
* `simulate_iter(...)` yields each analysis as it completes (for resumable dataset builds);
* `cyclic_pushover(height, axial_ratio)` -> (drift ratio [N], base shear N [N]).

OpenSees keeps one global model per process, so analyses run in worker processes through
`mcgru.simulate.runner` (a local pool, "spawn" context: a calling script needs
``if __name__ == "__main__":``; or, with ``scheduler=``, the worker processes of a Dask
distributed cluster), one analysis per task, each with a wall-clock limit and the runner's
watchdog.
OpenSees is imported only in those workers (and by `properties` / `cyclic_pushover`, which build
one model in the calling process): ``import mcgru`` never loads it.

Statuses: "ok"; "collapsed" (|drift| > ``collapse_drift``); "failed" (no convergence after the
retry ladder `_opensees.RETRY_LADDER`, gravity not converging, or worker processes dying twice
while it ran);
"timeout" (``time_limit_s`` reached). A collapsed analysis keeps its history up to and including
the first step past the collapse drift (NaN after); failed and timed-out rows are all NaN, never
zeros.

Model options of every function: ``section`` (a `ColumnSection`, or a mapping of its fields, e.g.
the ``section`` of `configs/structures/column.yaml`; None: Ang et al. No. 3 with the PEER
database's confinement) and ``geometric_transformation`` ("pdelta", the default, or "linear").
"""

from __future__ import annotations

import dataclasses
import functools
import math
import os
from collections.abc import Iterator

import numpy as np

from mcgru.simulate import Drift, Feature, Input, Response, Simulator, runner
from mcgru.simulate import _column_model as model
from mcgru.simulate._inputs import check_analysis_options, check_batch

TRANSFORMATIONS = tuple(model.TRANSFORMATIONS)
MODEL_OPTIONS = ("section", "geometric_transformation")
"""Keyword arguments that change the model (and so `properties`), not only the analysis."""
ColumnSection = model.ColumnSection

COLLAPSE_DRIFT = 0.10
"""Default collapse limit: |top displacement| / height."""

TIME_LIMIT_S = 60.0
"""Default wall-clock limit per analysis, s (the runner's watchdog acts
`mcgru.simulate.runner.WATCHDOG_GRACE_S` after it)."""


@dataclasses.dataclass(frozen=True)
class ColumnResult:
    """Batch result. displacement [n, T] float64 m (collapsed: NaN after the collapse step;
    failed / timeout: NaN rows); status, reason [n] str."""

    displacement: np.ndarray
    status: np.ndarray
    reason: np.ndarray

    @property
    def ok(self) -> np.ndarray:
        """[n] bool, True where status == "ok"."""
        return self.status == "ok"


@functools.lru_cache(maxsize=None)
def _properties(height: float, axial_ratio: float, section: ColumnSection,
                geometric_transformation: str) -> tuple[float, float, float]:
    return model.properties(height, axial_ratio, section, geometric_transformation)


def properties(height: float, axial_ratio: float, *, section=None,
               geometric_transformation: str = "pdelta") -> tuple[float, float, float]:
    """Mass, initial lateral stiffness and natural frequency of one column, from the model.

    Args:
        height: column height H (m), > 0.
        axial_ratio: n = P / (f'c A_g), in (0, 1).
        section: a `ColumnSection`, a mapping of its fields, or None (Ang et al. No. 3; module docstring).
        geometric_transformation: "pdelta" (the default) or "linear" (module docstring).

    Returns:
        (mass = P / g in kg, k = m ω₁² in N/m from the tangent after gravity, f = ω₁ / 2π in Hz).
        Cached: the model build is deterministic.
    """
    height, axial_ratio = _check_column(height, axial_ratio)
    return _properties(height, axial_ratio, *_model_options(section, geometric_transformation))


def _model_options(section, geometric_transformation) -> tuple[ColumnSection, str]:
    if geometric_transformation not in TRANSFORMATIONS:
        raise ValueError(f"geometric_transformation {geometric_transformation!r} is not valid; "
                         f"valid: {', '.join(TRANSFORMATIONS)}")
    return ColumnSection.from_settings(section), geometric_transformation


def _check_column(height, axial_ratio) -> tuple[float, float]:
    height, axial_ratio = float(height), float(axial_ratio)
    if not (math.isfinite(height) and height > 0):
        raise ValueError(f"height must be a finite length > 0 (m), got {height!r}")
    if not (0 < axial_ratio < 1):
        raise ValueError(f"axial_ratio must lie in (0, 1) (P / (f'c A_g)), got {axial_ratio!r}")
    return height, axial_ratio


def cyclic_pushover(height: float = 1.6, axial_ratio: float = 0.38, *, section=None,
                    geometric_transformation: str = "pdelta", **cycles) -> tuple[np.ndarray, np.ndarray]:
    """Quasi-static cyclic pushover (paper Fig. 'hysteresis curves'); see
    `_column_model.cyclic_pushover` for ``drift_amplitudes``, ``cycles``, ``drift_increment``.

    Returns:
        (drift ratio u/H [N], base shear N [N]).
    """
    height, axial_ratio = _check_column(height, axial_ratio)
    section, geometric_transformation = _model_options(section, geometric_transformation)
    return model.cyclic_pushover(height, axial_ratio, section=section,
                                 geometric_transformation=geometric_transformation, **cycles)


# --- worker side (mcgru.simulate.runner) ------------------------------------------------------

def _quiet() -> None:
    """Each worker's setup: import OpenSees and silence its warnings (one per failed Newton
    attempt would bury the progress bar; the status and reason of each analysis say what
    happened)."""
    model.import_opensees().logFile(os.devnull, "-noEcho")


def _analysis(ag: np.ndarray, dt: float, structure: dict, **options):
    """One analysis in this (worker) process -> (displacement [T] m, status, reason)."""
    return model.transient(model.import_opensees(), ag, dt, structure["height"], structure["axial_ratio"],
                           **options)


# --- parent side -------------------------------------------------------------------------------

def _check_inputs(ground_acceleration, dt, height, axial_ratio, time_limit_s, collapse_drift,
                  tolerance, workers, section, geometric_transformation):
    ag, dt, params = check_batch(ground_acceleration, dt, height=height, axial_ratio=axial_ratio)
    if np.any(params["axial_ratio"] >= 1):
        raise ValueError(f"axial_ratio must lie in (0, 1), got max {params['axial_ratio'].max()!r}")
    section, geometric_transformation = _model_options(section, geometric_transformation)
    options = dict(check_analysis_options(time_limit_s, collapse_drift, tolerance, workers), section=section,
                   geometric_transformation=geometric_transformation)
    return ag, dt, params["height"], params["axial_ratio"], options


def simulate_iter(
    ground_acceleration,
    dt: float,
    height,
    axial_ratio,
    *,
    workers: int | None = None,
    time_limit_s: float = TIME_LIMIT_S,
    collapse_drift: float = COLLAPSE_DRIFT,
    tolerance: float = model.DEFAULT_TOLERANCE,
    section=None,
    geometric_transformation: str = "pdelta",
    scheduler=None,
) -> Iterator[tuple[int, np.ndarray, str, str]]:
    """Run the analyses in worker processes; the iterator yields each as it completes (any order).

    Args: as `simulate`, and ``scheduler``: None (a local pool of ``workers`` processes), or a
        Dask distributed scheduler's address (``tcp://host:8786``) or a `distributed.Client`:
        one task per analysis on that cluster's workers (`mcgru.simulate.runner`; ``workers``
        is then unused), with the same statuses and time limits.

    Returns:
        An iterator of (row index, displacement [T] m, status, reason), exactly once per row.
        Inputs are checked (ValueError) when this is called, before any analysis starts.
    """
    ag, dt, heights, ratios, options = _check_inputs(
        ground_acceleration, dt, height, axial_ratio, time_limit_s, collapse_drift, tolerance, workers,
        section, geometric_transformation)
    return runner.run(_analysis, ag, dt, {"height": heights, "axial_ratio": ratios}, options,
                      time_limit_s=options["time_limit_s"], workers=workers, scheduler=scheduler, init=_quiet)


def simulate(
    ground_acceleration,
    dt: float,
    height,
    axial_ratio,
    *,
    workers: int | None = None,
    time_limit_s: float = TIME_LIMIT_S,
    progress=None,
    collapse_drift: float = COLLAPSE_DRIFT,
    tolerance: float = model.DEFAULT_TOLERANCE,
    section=None,
    geometric_transformation: str = "pdelta",
) -> ColumnResult:
    """Top displacement of RC columns under horizontal ground motion, one analysis per row.

    Args:
        ground_acceleration: [n, T] m/s², sample k at t = k·dt (linear in between).
        dt: the records' step, s.
        height: [n] or scalar, m.
        axial_ratio: [n] or scalar, n = P / (f'c A_g) in (0, 1).
        workers: worker processes (default the cores this process may use, `mcgru.platform.cores`; at most n).
        time_limit_s: wall-clock limit per analysis (s); 0 makes every analysis "timeout".
        progress: None -> a tqdm bar with ETA when n >= 4; False -> none; a tqdm-like object
            (its ``update(1)`` is called per analysis); or a callable ``progress(done, total)``.
        collapse_drift: |u| / H beyond which an analysis stops as "collapsed".
        tolerance: NormDispIncr tolerance of the Newton iterations (m); the retry ladder relaxes
            it at most tenfold, so an unreachable value (e.g. 1e-300) plants a "failed" case.
        section: a `ColumnSection`, a mapping of its fields, or None (Ang et al. No. 3; module docstring).
        geometric_transformation: "pdelta" (the default) or "linear" (module docstring).

    Returns:
        ColumnResult(displacement [n, T] float64 m relative to the base with x[:, 0] = 0; a
        collapsed row holds its history up to the step past the collapse drift, NaN after;
        failed / timeout rows are NaN; status [n] in `mcgru.simulate.STATUSES`; reason [n]: why not ok, or for
        an ok analysis how many steps the retry ladder rescued, "" when none).
    """
    ag = np.asarray(ground_acceleration, dtype=np.float64)
    results = simulate_iter(ag, dt, height, axial_ratio, workers=workers, time_limit_s=time_limit_s,
                            collapse_drift=collapse_drift, tolerance=tolerance, section=section,
                            geometric_transformation=geometric_transformation)
    n = ag.shape[0]
    displacement = np.full(ag.shape, np.nan)
    status = np.empty(n, dtype=object)
    reason = np.empty(n, dtype=object)
    bar = None
    if progress is None and n >= 4:
        from tqdm.auto import tqdm

        bar = tqdm(total=n, unit="analysis", desc="column")
    for done, (index, row, row_status, row_reason) in enumerate(results, start=1):
        displacement[index] = row
        status[index], reason[index] = row_status, row_reason
        if bar is not None:
            bar.update()
        elif hasattr(progress, "update"):
            progress.update(1)
        elif callable(progress):
            progress(done, n)
    if bar is not None:
        bar.close()
    return ColumnResult(displacement, status.astype(str), reason.astype(str))


def features(height, axial_ratio, *, section=None, geometric_transformation: str = "pdelta") -> np.ndarray:
    """The network's features of every column [n]: (mass kg, initial lateral stiffness N/m) [n, 2]."""
    rows = [properties(h, n, section=section, geometric_transformation=geometric_transformation)[:2]
            for h, n in zip(np.atleast_1d(height), np.atleast_1d(axial_ratio))]
    return np.array(rows, dtype=np.float64).reshape(-1, 2)


SIMULATOR = Simulator(
    name="column",
    inputs=(Input("height", "m", column="height_m"),
            Input("axial_ratio", "1", bounds=(0.0, 1.0))),  # n = P / (f'c A_g)
    # eq. 4's mass and stiffness, log-scaled: they span a factor of 6 and 25 across the columns
    # (k ∝ 1/H³), and a linear map would put the flexible columns, which respond most, near -1
    features=(Feature("mass", "kg", "log"), Feature("stiffness", "N/m", "log")),
    responses=(Response("displacement", "m"),),  # of the top, relative to the base
    drift=Drift("displacement", "height"),
    simulate_iter=simulate_iter, derive=features, model_options=MODEL_OPTIONS,
    sources=("mcgru.simulate.column", "mcgru.simulate._column_model", "mcgru.simulate._opensees",
             "mcgru.simulate._inputs"),
    distributed=True,
    examples={"height": (1.6, 2.1), "axial_ratio": (0.38, 0.15)},  # Table 10's test columns 1 and 3
    example_pga_g=0.3, batched=False)
