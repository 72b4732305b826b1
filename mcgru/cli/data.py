"""`mcgru data` (build or find a case's cached dataset) and `mcgru simulate` (one ground-truth response).

Heavy modules (simulators, record preparation, torch) are imported inside the handlers, so
finding an existing dataset stays well under a second.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from mcgru.data import cases


def register(subparsers) -> None:
    data = subparsers.add_parser(
        "data",
        help="build (or find) the cached dataset of a case and print its summary",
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
                      help="run the column's analyses on a Dask distributed cluster, e.g. tcp://host:8786 "
                           "(default: $MCGRU_SCHEDULER, else a local process pool); the same dataset either way")
    data.set_defaults(handler=run_data)

    simulate = subparsers.add_parser(
        "simulate",
        help="simulate one response and write it as CSV (time, ground acceleration, displacement)",
        description="Ground truth for one structure under one record scaled to a PGA: CSV columns "
        "time_s, ground_acceleration_m_s2, displacement_m.",
    )
    simulate.add_argument("case", choices=cases.CASES)
    simulate.add_argument("--record", required=True,
                          help="a record id such as farfield/12a (see `mcgru records`) or a PEER .AT2 file")
    simulate.add_argument("--pga", type=float, required=True, help="PGA the record is scaled to, g")
    for name, (unit, users) in _structure_options().items():
        simulate.add_argument(f"--{name.replace('_', '-')}", type=float, help=f"{unit} ({', '.join(users)})")
    simulate.add_argument("--out", required=True, type=Path, help="CSV file to write")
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


def _structure_options() -> dict[str, tuple[str, list[str]]]:
    """{structure input: (unit, simulators taking it)} over every registered simulator."""
    from mcgru import simulate

    options: dict[str, tuple[str, list[str]]] = {}
    for name in simulate.REGISTRY:
        for item in simulate.get(name).structure_inputs:
            options.setdefault(item.name, (item.unit, []))[1].append(name)
    return options


def _flag(name: str) -> str:
    return f"--{name.replace('_', '-')}"


def _structure_arguments(args, simulator) -> dict:
    """The simulator's structure keywords from the arguments, checked for the case."""
    wanted = simulator.input_names
    given = [name for name in _structure_options() if getattr(args, name) is not None]
    foreign = [name for name in given if name not in wanted]
    if foreign:
        raise ValueError(f"case {args.case} ({simulator.name}) is given by {' and '.join(map(_flag, wanted))}, "
                         f"not {'/'.join(map(_flag, foreign))}")
    for name in wanted:
        _check_positive(name.replace("_", "-"), getattr(args, name))
    return {name: getattr(args, name) for name in wanted}


def load_record(record: str):
    """A unit-PGA record [T] (m/s² at 1 g) and its dt (s): a groundmotions id or an .AT2 path."""
    from mcgru import groundmotions

    path = Path(record)
    if path.suffix.lower() == ".at2" or path.is_file():
        acceleration, dt, _ = groundmotions.read_at2(path)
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

    _check_positive("pga", args.pga)
    simulator = simulate.get(cases.load_case(args.case)["simulator"]["name"])
    structure = _structure_arguments(args, simulator)
    if not args.out.parent.is_dir():
        raise ValueError(f"--out {args.out}: directory {args.out.parent} does not exist")
    unit_record, dt = load_record(args.record)
    ground = unit_record * args.pga  # records are at 1 g
    [(_, displacement, status, reason)] = simulator.simulate_iter(
        ground[None], dt, **{k: np.array([v]) for k, v in structure.items()}, **cases.simulator_options(args.case))
    if status not in ("ok", "collapsed"):
        print(f"mcgru simulate: the analysis ended {status!r}: {reason}; no response written", file=sys.stderr)
        return 1
    if status == "collapsed":
        print(f"mcgru simulate: the structure collapsed ({reason}); the history is written up to there, "
              f"NaN after", file=sys.stderr)
    table = np.column_stack([np.arange(len(ground)) * dt, ground, displacement])
    np.savetxt(args.out, table, delimiter=",", fmt="%.10g", comments="",
               header="time_s,ground_acceleration_m_s2,displacement_m")
    print(f"wrote {args.out} ({len(ground)} steps at dt = {dt} s, peak |displacement| "
          f"{np.nanmax(np.abs(displacement)):.4g} m)")
    return 0
