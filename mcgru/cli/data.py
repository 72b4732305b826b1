"""`mcgru data` (build or find a case's cached dataset) and `mcgru simulate` (one ground-truth
history of every response of a structure given by its inputs).

Heavy modules (simulators, record preparation, torch) are imported inside the handlers, so
finding an existing dataset stays well under a second.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from mcgru.cli import _common
from mcgru.data import cases


def register(subparsers) -> None:
    data = subparsers.add_parser(
        "data",
        description="Build the HDF5 dataset of a case once (resumable: rerun after an interruption) "
        "and reuse it; prints its path, sample counts and a per-structure summary.",
    )
    data.add_argument("case", choices=cases.CASES)
    data.add_argument("--preset", choices=cases.PRESETS, default="paper", help="default: paper")
    data.add_argument("--data-dir", help="dataset directory (default: $MCGRU_DATA_DIR or data/)")
    data.add_argument("--fixed-structure", metavar="NAME",
                      help="one structure in every split (the case's fixed_structures, e.g. baseline)")
    data.add_argument("--ground-motions", choices=cases.GROUND_MOTION_SETS, default="farfield",
                      help="test records: farfield (default) or an out-of-distribution near-field set")
    data.add_argument("--scheduler", metavar="ADDRESS",
                      help="run the analyses of a simulator whose analyses are processes (the column) on a Dask "
                           "distributed cluster, e.g. tcp://host:8786 (default: $MCGRU_SCHEDULER, else a local "
                           "process pool); the same dataset either way")
    data.set_defaults(handler=run_data)

    simulate = subparsers.add_parser(
        "simulate",
        description="Ground truth for one structure, given by the inputs of the case's simulator, "
        "under one record scaled to a PGA: CSV columns time_s, ground_acceleration_m_s2 and one per "
        "response (<name>_<unit>, e.g. displacement_m).",
    )
    simulate.add_argument("case", choices=cases.CASES)
    simulate.add_argument("--record", required=True,
                          help="a record id such as farfield/12a (see `mcgru records`) or a PEER .AT2 file")
    simulate.add_argument("--pga", type=float, required=True, help="PGA the record is scaled to, g")
    simulate.add_argument("--out", required=True, type=Path, help="CSV file to write")
    _common.structure_arguments(simulate, ("inputs",))
    simulate.set_defaults(handler=run_simulate)


def run_data(args: argparse.Namespace) -> int:
    from mcgru.data.cache import find_or_build, format_summary, load_summary

    try:
        path, built = find_or_build(args.case, args.preset, data_dir=args.data_dir,
                                    ground_motion_set=args.ground_motions, fixed_structure=args.fixed_structure,
                                    scheduler=args.scheduler)
    except KeyboardInterrupt:
        print("mcgru data: interrupted; run the same command again to resume", file=sys.stderr)
        return 130
    print(f"{'built' if built else 'found'} {path}")
    print(format_summary(load_summary(path)))
    print(f"summary: {path}.summary.json")
    return 0


def _check_positive(name: str, value) -> None:
    if value is None or not value > 0 or value == float("inf"):
        raise ValueError(f"--{name} must be a finite number > 0, got {value}")


def load_record(record: str):
    """A unit-PGA record [T] (m/s² at 1 g) and its dt (s): a groundmotions id or an .AT2 path."""
    from mcgru.data import groundmotions
    from mcgru.prediction.predictor import record_within_limits

    path = Path(record)
    if path.suffix.lower() == ".at2" or path.is_file():
        acceleration, dt, _ = groundmotions.read_at2(path)
        try:  # the limits of a prediction, before the record is resampled (as the served model's)
            record_within_limits(acceleration, dt)
        except ValueError as err:
            raise ValueError(f"{path}: {err}") from None
        return groundmotions.prepare_record(acceleration, dt), groundmotions.DT
    set_name = record.split("/")[0]
    if set_name not in groundmotions.SETS:
        raise ValueError(f"--record {record!r} is neither an .AT2 file nor a record id '<set>/<id>' with set one of "
                         f"{', '.join(groundmotions.SETS)} (see `mcgru records`)")
    prepared = groundmotions.load_set(set_name)
    if record not in prepared.ids:
        raise ValueError(f"--record {record!r} is not in set {set_name}; valid ids: {', '.join(prepared.ids)}")
    return prepared.acceleration[prepared.ids.index(record)], prepared.dt


def run_simulate(args: argparse.Namespace) -> int:
    import numpy as np

    from mcgru import simulate
    from mcgru.prediction.predictor import response_columns

    _check_positive("pga", args.pga)
    signature = cases.signature(args.case)
    simulator = simulate.get(signature.simulator)
    given = _common.structure_values(args)
    if set(given) != set(signature.input_names):
        raise ValueError(f"case {args.case} ({signature.simulator}) is given by {_common.flags(signature.input_names)}"
                         f" (or --input NAME=VALUE), got {_common.flags(given)}")
    structure = signature.check_inputs(given)
    if not args.out.parent.is_dir():
        raise ValueError(f"--out {args.out}: directory {args.out.parent} does not exist")
    unit_record, dt = load_record(args.record)
    ground = unit_record * args.pga  # records are at 1 g
    [(_, responses, status, reason)] = simulator.simulate_iter(
        ground[None], dt, **{k: np.array([v]) for k, v in structure.items()}, **cases.simulator_options(args.case))
    if status not in ("ok", "collapsed"):
        print(f"mcgru simulate: the analysis ended {status!r}: {reason}; no response written", file=sys.stderr)
        return 1
    if status == "collapsed":
        print(f"mcgru simulate: the structure collapsed ({reason}); the history is written up to there, "
              f"NaN after", file=sys.stderr)
    responses = simulator.as_responses(responses, status, len(ground))  # [T, R]
    table = np.column_stack([np.arange(len(ground)) * dt, ground, responses])
    np.savetxt(args.out, table, delimiter=",", fmt="%.10g", comments="",
               header=",".join(["time_s", "ground_acceleration_m_s2", *response_columns(signature)]))
    peaks = ", ".join(f"{r.name} {np.nanmax(np.abs(responses[:, i])):.4g} {r.unit}"
                      for i, r in enumerate(signature.responses))
    print(f"wrote {args.out} ({len(ground)} steps at dt = {dt} s, peak |response|: {peaks})")
    return 0
