"""Case 4 (issue 20): a 2-D, 3-storey, 1-bay RC moment frame in OpenSees.

The model (force-based fibre columns and beams, Mander-confined cores, Steel02 bars, P-Delta
columns, floor masses lumped at the floors, gravity first, 5 % Rayleigh damping on modes 1 and
2) is described in `mcgru.simulate._frame_model` and docs/frame.md. This module is the public,
batch interface:

* `properties(storey_height, floor_mass, column_depth)` -> periods (s) of modes 1-3 after
  gravity, and `features` of many frames -> [n, 4]: what the network is fed;
* `simulate_iter(ground_acceleration [n, T], dt, storey_height [n], floor_mass [n],
  column_depth [n])` yields each analysis as it completes: floor displacements [T, 3] (m);
* `pushover(...)` -> (roof drift [N], base shear N [N]).

Analyses run in worker processes through `mcgru.simulate.runner` exactly as the column's
(statuses "ok", "collapsed" (max |inter-storey drift| > ``collapse_drift``), "failed",
"timeout"; the retry ladder the column uses too, `_opensees.RETRY_LADDER`). OpenSees is
imported only in those workers and by `properties` / `pushover`, which build one model in the
calling process.

Model options: ``section`` (a `FrameDesign` or a mapping of its fields, the ``section`` of
`configs/structures/frame.yaml`; None: the defaults) and ``geometric_transformation`` of the
columns ("pdelta", the default, or "linear").
"""

from __future__ import annotations

import functools
import os
from collections.abc import Iterator

import numpy as np

from mcgru.simulate import Drift, Feature, Input, Response, Simulator, runner
from mcgru.simulate import _frame_model as model
from mcgru.simulate._inputs import check_analysis_options, check_batch

FrameDesign = model.FrameDesign
MODEL_OPTIONS = ("section", "geometric_transformation")
COLLAPSE_DRIFT = 0.10
"""Default collapse limit on the largest |inter-storey drift|."""
TIME_LIMIT_S = 120.0
"""Default wall-clock limit per analysis, s (a 30 s record takes about 3 s)."""
INPUTS = (Input("storey_height", "m", bounds=(2.0, 6.0)),
          Input("floor_mass", "kg", bounds=(5.0e3, 5.0e5)),
          Input("column_depth", "m", bounds=(0.25, 1.0)))


def _model_options(section, geometric_transformation) -> tuple[FrameDesign, str]:
    if geometric_transformation not in model.TRANSFORMATIONS:
        raise ValueError(f"geometric_transformation {geometric_transformation!r} is not valid; "
                         f"valid: {', '.join(model.TRANSFORMATIONS)}")
    return FrameDesign.from_settings(section), geometric_transformation


@functools.lru_cache(maxsize=None)
def _properties(storey_height, floor_mass, column_depth, design, geometric_transformation) -> tuple[float, ...]:
    return tuple(model.properties(storey_height, floor_mass, column_depth, design, geometric_transformation))


def _check(storey_height, floor_mass, column_depth) -> tuple[float, float, float]:
    return tuple(item.check(value) for item, value in zip(INPUTS, (storey_height, floor_mass, column_depth)))


def properties(storey_height: float, floor_mass: float, column_depth: float, *, section=None,
               geometric_transformation: str = "pdelta") -> np.ndarray:
    """Periods (s) [3] of modes 1-3 after gravity, from the model (cached: deterministic)."""
    values = _check(storey_height, floor_mass, column_depth)
    return np.array(_properties(*values, *_model_options(section, geometric_transformation)))


def features(storey_height, floor_mass, column_depth, *, section=None,
             geometric_transformation: str = "pdelta") -> np.ndarray:
    """The network's features [n, 4]: floor mass (kg), storey height (m), periods of modes 1
    and 2 after gravity (s)."""
    rows = [(m, h, *properties(h, m, d, section=section, geometric_transformation=geometric_transformation)[:2])
            for h, m, d in zip(np.atleast_1d(storey_height), np.atleast_1d(floor_mass), np.atleast_1d(column_depth))]
    return np.array(rows, dtype=np.float64).reshape(-1, 4)


def pushover(storey_height: float, floor_mass: float, column_depth: float, *, section=None,
             geometric_transformation: str = "pdelta", **steps) -> tuple[np.ndarray, np.ndarray]:
    """Monotonic inverted-triangle pushover (`_frame_model.pushover`: ``roof_drift``,
    ``increment``) -> (roof drift [N], base shear N [N])."""
    values = _check(storey_height, floor_mass, column_depth)
    design, transformation = _model_options(section, geometric_transformation)
    return model.pushover(*values, design=design, geometric_transformation=transformation, **steps)


# --- worker side (mcgru.simulate.runner) ------------------------------------------------------

def _quiet() -> None:
    """Each worker's setup: import OpenSees and silence its warnings."""
    model.import_opensees().logFile(os.devnull, "-noEcho")


def _analysis(ag: np.ndarray, dt: float, structure: dict, **options):
    """One analysis in this (worker) process -> (floor displacements [T, 3] m, status, reason)."""
    return model.transient(model.import_opensees(), ag, dt, structure["storey_height"], structure["floor_mass"],
                           structure["column_depth"], **options)


# --- parent side -------------------------------------------------------------------------------

def simulate_iter(ground_acceleration, dt: float, storey_height, floor_mass, column_depth, *,
                  workers: int | None = None, time_limit_s: float = TIME_LIMIT_S,
                  collapse_drift: float = COLLAPSE_DRIFT, tolerance: float = model.DEFAULT_TOLERANCE,
                  section=None, geometric_transformation: str = "pdelta",
                  scheduler=None) -> Iterator[tuple[int, np.ndarray, str, str]]:
    """Run the analyses in worker processes (or on ``scheduler``'s Dask cluster); yields (row,
    floor displacements [T, 3] m, status, reason) as each completes, exactly once per row.

    Args: as `mcgru.simulate.column.simulate_iter`; ``collapse_drift`` bounds the largest
    |inter-storey drift|. Inputs are checked (ValueError) before any analysis starts.
    """
    ag, dt, structure = check_batch(ground_acceleration, dt, storey_height=storey_height, floor_mass=floor_mass,
                                    column_depth=column_depth)
    for item in INPUTS:
        for value in structure[item.name]:
            item.check(value)
    design, transformation = _model_options(section, geometric_transformation)
    options = dict(check_analysis_options(time_limit_s, collapse_drift, tolerance, workers), design=design,
                   geometric_transformation=transformation)
    return runner.run(_analysis, ag, dt, structure, options, time_limit_s=options["time_limit_s"], workers=workers,
                      scheduler=scheduler, init=_quiet)


SIMULATOR = Simulator(
    name="frame",
    inputs=INPUTS,
    # the floor mass and the periods span factors of 2-4 across the frames: log-scaled
    features=(Feature("floor_mass", "kg", "log"), Feature("storey_height", "m"),
              Feature("period_1", "s", "log"), Feature("period_2", "s", "log")),
    responses=tuple(Response(f"floor_{k}", "m") for k in range(1, model.N_STOREYS + 1)),  # relative to the ground
    drift=(Drift("floor_1", "storey_height"), Drift("floor_2", "storey_height", below="floor_1"),
           Drift("floor_3", "storey_height", below="floor_2")),  # the largest |inter-storey drift|
    simulate_iter=simulate_iter, derive=features, model_options=MODEL_OPTIONS,
    sources=("mcgru.simulate.frame", "mcgru.simulate._frame_model", "mcgru.simulate._column_model",
             "mcgru.simulate._opensees", "mcgru.simulate._inputs"),
    distributed=True,
    examples={"storey_height": (3.5, 3.0), "floor_mass": (50e3, 40e3), "column_depth": (0.5, 0.45)},
    example_pga_g=0.3, batched=False)
