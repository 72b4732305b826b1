"""`mcgru fragility`: fragility curves of structures from a trained surrogate (a multiple-stripe
analysis, a lognormal fit per damage state, a band from the calibrated intervals), checked with
--check against the case's simulator; at one stripe, each damage state's probability per
structure (the regional assessment of many buildings, ``--structures CSV``). docs/fragility.md.
"""

from __future__ import annotations

import sys
from pathlib import Path

from mcgru.cli import _common

STRUCTURE_SOURCES = "--height/--input ... (one structure), --structure NAME, --test-structures or --structures CSV"


def register(subparsers) -> None:
    from mcgru.fragility.study import RECORD_SETS

    fragility = subparsers.add_parser(
        "fragility",
        description="Fragility curves from a trained run: every record of --records scaled to every --stripes PGA "
                    "(g) and predicted on each structure; each damage state of the case (a peak drift, "
                    "configs/cases/<case>.yaml damage_states) gets a lognormal curve fitted by maximum likelihood "
                    "(median theta, dispersion beta; Baker 2015) and a band from the calibrated intervals. "
                    "--check runs the case's simulator on the same analyses and fits the same curves. Writes "
                    "OUT/fragility.csv, stripes.csv and fragility.png, or with one stripe OUT/scenario.csv (each "
                    "structure's probability of passing each state), and logs an MLflow run in experiment "
                    "'fragility' tagged with the model's run id.")
    fragility.add_argument("source", nargs="?", metavar="RUN_ID",
                           help="a run id (its checkpoint/best.pt) or a checkpoint file")
    fragility.add_argument("--latest", metavar="CASE",
                           help="instead of RUN_ID: the latest FINISHED paper-scale mcgru training of CASE "
                                "in the store")
    fragility.add_argument("--structure", dest="names", action="append", default=[], metavar="NAME",
                           help="a structure of the run's dataset by name, e.g. test/1 (repeatable)")
    fragility.add_argument("--test-structures", action="store_true", help="every test structure of the run's dataset")
    fragility.add_argument("--structures", type=Path, metavar="CSV",
                           help="one structure per row, columns its inputs (e.g. height, axial_ratio)")
    fragility.add_argument("--records", default="farfield", metavar="SET|DIR",
                           help=f"a record set ({', '.join(RECORD_SETS)}; default farfield) or a folder of .AT2 files")
    fragility.add_argument("--stripes", type=float, nargs="+", metavar="G",
                           help="PGAs (g) of the stripes, inside the trained range unless --allow-extrapolation "
                                "(default: 6 spread over it); one stripe: the scenario of each structure")
    fragility.add_argument("--check", action="store_true",
                           help="run the case's simulator on the same analyses (its pool and time limits) and compare")
    fragility.add_argument("--scheduler", metavar="ADDRESS",
                           help="with --check: run the simulator's analyses on a Dask distributed cluster")
    fragility.add_argument("--level", type=_common.band_level, metavar="L",
                           help="nominal level of the band, in (0, 1) (default: the run's, 0.9 unless it said "
                                "otherwise)")
    fragility.add_argument("--out", type=Path, default=Path("fragility"), help="output folder (default: fragility/)")
    fragility.add_argument("--allow-extrapolation", action="store_true",
                           help="analyse stripes and structures outside the training ranges too (with a warning)")
    _common.tracking_arguments(fragility)
    _common.structure_arguments(fragility, ("inputs",))
    fragility.set_defaults(handler=_fragility)


def _csv_targets(path: Path) -> list:
    from mcgru.cli.predict import _number, _read_csv
    from mcgru.fragility.analysis import Target

    return [Target(f"row {n}", {k: _number(path, n, k, v) for k, v in values.items()}) for n, values in _read_csv(path)]


def _request(args):
    """The `mcgru.fragility.analysis.Request` of the arguments; ValueError in one line for any
    that do not go together (before the checkpoint is read)."""
    from mcgru.fragility.analysis import Request, Target

    if (args.source is None) == (args.latest is None):
        raise ValueError("give a RUN_ID (or a checkpoint file), or --latest CASE")
    given = _common.structure_values(args)
    sources = [name for name, used in (("structure inputs", bool(given)), ("--structure", bool(args.names)),
                                       ("--test-structures", args.test_structures),
                                       ("--structures", args.structures is not None)) if used]
    if len(sources) != 1:
        raise ValueError(f"give the structures one way: {STRUCTURE_SOURCES}"
                         + (f"; got {', '.join(sources)}" if sources else ""))
    if args.scheduler is not None and not args.check:
        raise ValueError("--scheduler runs the simulator's analyses: it goes with --check")
    if args.out.exists() and not args.out.is_dir():
        raise ValueError(f"--out {args.out} is a file; the outputs go to a folder")
    targets = (Target("given", given),) if given else tuple(_csv_targets(args.structures)) if args.structures else ()
    source = args.source or _latest(args.latest, _common.tracking_uri(args))
    return Request(source, _common.tracking_uri(args), targets, args.test_structures, tuple(args.names), args.records,
                   None if args.stripes is None else tuple(args.stripes), args.level, args.check,
                   args.allow_extrapolation, args.scheduler)


def _latest(case: str, tracking_uri: str | None) -> str:
    from mcgru.data import cases
    from mcgru.fragility import latest_run

    cases.check_choice("case", case, cases.CASES)
    run_id = latest_run(case, tracking_uri)
    print(f"mcgru fragility: the latest paper-scale mcgru run of {case}: {run_id}", file=sys.stderr)
    return run_id


def _fragility(args) -> int:
    from mcgru.fragility import analysis, report

    request = _request(args)
    result = analysis.run(request)
    for line in result.warnings:
        print(f"mcgru fragility: warning: {line}", file=sys.stderr)
    outputs = report.write(result, args.out)
    for line in report.lines(result):
        print(line)
    run_id = report.log_run(result, outputs, request.tracking_uri)
    print(f"wrote {', '.join(str(p) for p in outputs)}; MLflow run {run_id} (experiment {report.EXPERIMENT})")
    return 0
