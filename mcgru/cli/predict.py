"""`mcgru predict`: the response histories of structures under records, from a trained model.

The structure is given in its own terms, the inputs of the simulator the model was trained on
(``--height 1.6 --axial-ratio 0.38`` for the column, or ``--input height=1.6``), whose features
are derived as the dataset derived them; or directly by the network's features (``--mass``,
``--stiffness``). Many at once: ``--batch CSV`` (one row per record, PGA and structure) or
``--records DIR --structures CSV`` (every .AT2 file of DIR under every structure and --pga).
Every one is checked against the model's training ranges before any is predicted
(`mcgru.prediction`, which the Python API shares).

A batch's --out folder: one that holds an earlier batch's outputs (``summary.csv``,
``histories/<n>.csv``) is refused before the checkpoint is read, unless --overwrite; then those
outputs alone are removed, once the new predictions are made, and nothing else there is touched
(refusing by default, rather than clearing: an earlier batch is computed work, and stale
histories of a larger one must not sit beside a new summary). ``summary.csv`` is written last and
whole (a temporary file renamed), so its presence means a complete batch; its text cells that a
spreadsheet would read as a formula (`FORMULA_STARTS`) begin with ``'``.
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

from mcgru.cli import _common

RECORD_COLUMN, PGA_COLUMN = "record", "pga"
"""The --batch CSV's columns besides the structure's."""
SUMMARY_FILE, HISTORIES_DIR = "summary.csv", "histories"
"""What a batch writes under --out."""
ALLOW_HINT = "pass --allow-extrapolation"
FORMULA_STARTS = ("=", "+", "-", "@", "\t", "\r")
"""How a CSV cell that a spreadsheet runs as a formula begins (OWASP, CSV injection): a text cell
of the summary beginning so is written with a leading ``'``; numbers are written as they are."""


def register(subparsers) -> None:
    predict = subparsers.add_parser(
        "predict",
        description="Predict every response history of a structure, given by the inputs of the "
                    "model's simulator (e.g. --height and --axial-ratio for the column) or by the "
                    "network's features (e.g. --mass and --stiffness), under a PEER .AT2 record (or a "
                    "record id) scaled to --pga; writes CSV (time_s, ground_acceleration_m_s2, one "
                    "column per response) and prints each response's peak and residual, and the drift. "
                    f"Many at once: --batch CSV (columns {RECORD_COLUMN}, {PGA_COLUMN} in g and the "
                    "structure's inputs or features, one row per prediction) or --records DIR --structures "
                    "CSV (every .AT2 file of DIR under every structure of CSV at every --pga); --out is then "
                    f"a folder: {HISTORIES_DIR}/<row>.csv and {SUMMARY_FILE} (per row the peak and residual "
                    "of every response, the peak drift and whether it passes the case's truncation drift).")
    predict.add_argument("source", metavar="CHECKPOINT",
                         help="a checkpoint (best.pt, or a run's Lightning .ckpt) or a RUN_ID")
    predict.add_argument("--record",
                         help="a PEER NGA .AT2 file or a record id such as farfield/12a (see `mcgru records`)")
    predict.add_argument("--pga", type=float, nargs="+", metavar="G",
                         help="peak ground acceleration (g); with --records one or more, each crossed")
    predict.add_argument("--batch", type=Path, metavar="CSV",
                         help=f"one prediction per row: columns {RECORD_COLUMN} (an id or .AT2 path, relative "
                              f"to the CSV's folder), {PGA_COLUMN} (g) and the structure's inputs or features")
    predict.add_argument("--records", type=Path, metavar="DIR",
                         help="a folder of .AT2 files, each under every structure of --structures")
    predict.add_argument("--structures", type=Path, metavar="CSV",
                         help="with --records: one structure per row, columns its inputs or its features")
    predict.add_argument("--out", required=True, type=Path,
                         help=f"CSV file to write (--record); a folder with {SUMMARY_FILE} and "
                              f"{HISTORIES_DIR}/ (--batch, --records)")
    predict.add_argument("--overwrite", action="store_true",
                         help=f"with --batch or --records: replace an earlier batch's {SUMMARY_FILE} and "
                              f"{HISTORIES_DIR}/<n>.csv in --out (nothing else there is touched)")
    predict.add_argument("--level", type=_common.band_level, metavar="L",
                         help="nominal level of the calibrated band, in (0, 1) (default: the one the run was "
                              "scored at, 0.9 unless its intervals.level said otherwise)")
    predict.add_argument("--allow-extrapolation", action="store_true",
                         help="predict even outside the training ranges (with a warning)")
    _common.tracking_arguments(predict)
    _common.structure_arguments(predict, ("inputs", "features"))
    predict.set_defaults(handler=_predict)


@dataclasses.dataclass(frozen=True)
class Row:
    """One prediction asked for: its label ("row 3"), record (an id or an .AT2 path), PGA (g)
    and structure as given ({name: value})."""

    label: str
    record: str
    pga: float
    given: dict[str, float]


def _check_pga(pga: float, where: str) -> float:
    import math

    if not (math.isfinite(pga) and pga > 0):
        raise ValueError(f"{where}: the PGA must be a finite number > 0 (g), got {pga!r}")
    return pga


def _read_csv(path: Path, required: tuple[str, ...] = ()) -> list[tuple[int, dict[str, str]]]:
    """(row number from 1, {column: text}) of each data row of a CSV with the ``required`` columns."""
    import csv

    if not path.is_file():
        raise ValueError(f"{path}: no such file")
    with open(path, newline="") as f:
        reader = csv.reader(f)
        header = [name.strip().replace("-", "_") for name in next(reader, [])]
        rows = [(n, dict(zip(header, (v.strip() for v in values))))
                for n, values in enumerate((v for v in reader if any(x.strip() for x in v)), start=1)]
    missing = [name for name in required if name not in header]
    if missing or len(header) <= len(required):
        raise ValueError(f"{path}: needs the columns {', '.join(required) or '(none)'} and the structure's "
                         f"inputs or features; it has {', '.join(header) or 'no header'}")
    if not rows:
        raise ValueError(f"{path}: no rows")
    return rows


def _number(path: Path, n: int, column: str, text: str) -> float:
    try:
        return float(text)
    except ValueError:
        raise ValueError(f"{path} row {n}, column {column}: {text!r} is not a number") from None


def _batch_rows(path: Path) -> list[Row]:
    rows = []
    for n, values in _read_csv(path, (RECORD_COLUMN, PGA_COLUMN)):
        record = values[RECORD_COLUMN]
        if Path(record).suffix.lower() == ".at2" and not Path(record).is_absolute():
            record = str(path.parent / record)
        given = {k: _number(path, n, k, v) for k, v in values.items() if k not in (RECORD_COLUMN, PGA_COLUMN)}
        pga = _check_pga(_number(path, n, PGA_COLUMN, values[PGA_COLUMN]), f"{path} row {n}")
        rows.append(Row(f"row {n}", record, pga, given))
    return rows


def _crossed_rows(folder: Path, structures: Path, pgas: list[float]) -> list[Row]:
    if not folder.is_dir():
        raise ValueError(f"--records {folder}: no such folder")
    records = sorted(p for p in folder.iterdir() if p.suffix.lower() == ".at2")
    if not records:
        raise ValueError(f"--records {folder}: no .AT2 file in it")
    given = [{k: _number(structures, n, k, v) for k, v in values.items()} for n, values in _read_csv(structures)]
    cells = [(str(r), pga, g) for r in records for g in given for pga in pgas]
    return [Row(f"row {i}", record, pga, g) for i, (record, pga, g) in enumerate(cells, start=1)]


def _rows(args) -> tuple[list[Row], bool]:
    """The predictions asked for, and whether they are a batch (--out a folder)."""
    modes = [flag for flag, value in (("--record", args.record), ("--batch", args.batch), ("--records", args.records))
             if value is not None]
    if len(modes) != 1:
        raise ValueError("give one of --record (one record), --batch CSV, or --records DIR with --structures CSV"
                         + (f"; got {', '.join(modes)}" if modes else ""))
    if (args.structures is None) != (args.records is None):
        raise ValueError("--records DIR and --structures CSV go together (every record under every structure)")
    given = _common.structure_values(args)
    if args.record is None and given:
        raise ValueError(f"the structures come from {args.batch or args.structures}; leave out "
                         f"{_common.flags(given)}")
    pgas = [_check_pga(p, "--pga") for p in args.pga or []]
    if args.batch is not None:
        if pgas:
            raise ValueError(f"--batch takes each row's PGA from its {PGA_COLUMN} column; leave out --pga")
        return _batch_rows(args.batch), True
    if not pgas:
        raise ValueError("--pga is required with --record and --records")
    if args.records is not None:
        return _crossed_rows(args.records, args.structures, pgas), True
    if len(pgas) != 1:
        raise ValueError(f"--record takes one --pga, got {len(pgas)}")
    return [Row("", args.record, pgas[0], given)], False


def _predict(args) -> int:
    import numpy as np

    from mcgru.cli.data import load_record
    from mcgru.prediction import Predictor, refuse_outside, report, summarize
    from mcgru.tracking import checkpoint_source

    rows, batch = _rows(args)  # --level was checked by argparse
    earlier = _check_out(args.out, batch, args.overwrite)  # before any work
    path, _, _ = checkpoint_source(args.source, _common.tracking_uri(args))
    predictor = Predictor.from_checkpoint(path)  # once, for every row
    spelling = {} if batch else {"spell": _common.flags}  # a batch's names are its CSV's columns
    structures: dict[tuple, object] = {}  # one derivation per distinct structure (the column's: OpenSees)
    for row in rows:
        key = tuple(sorted(row.given.items()))
        if key not in structures:
            try:
                structures[key] = predictor.structure(row.given, **spelling)
            except ValueError as err:
                raise ValueError(f"{row.label}: {err}" if batch else str(err)) from None
    checked = [structures[tuple(sorted(row.given.items()))] for row in rows]
    records = {}  # [T] m/s² at 1 g, prepared at DT: each record once
    for row in rows:
        if row.record not in records:
            try:
                records[row.record] = load_record(row.record)[0]
            except ValueError as err:
                raise ValueError(f"{row.label}: {err}" if batch else str(err)) from None
    problems = [predictor.problems(s, row.pga) for s, row in zip(checked, rows)]
    for line in refuse_outside(problems, allow_extrapolation=args.allow_extrapolation, hint=ALLOW_HINT,
                               labels=[row.label for row in rows] if batch else None):
        print(f"mcgru predict: warning: extrapolating: {line}", file=sys.stderr)
    ground = np.stack([records[row.record] * row.pga for row in rows])  # [n, T] m/s² at each PGA
    responses = predictor.responses(ground, checked)  # [n, T, R]
    band = predictor.band(responses, checked, [row.pga for row in rows], args.level) if predictor.calibrated else None
    if band is None:
        print(f"mcgru predict: {args.source} carries no calibrated band (trained before bands existed): the "
              "responses alone are written", file=sys.stderr)
    summaries = [summarize(predictor.signature, r, s, predictor.dt, predictor.truncation_drift)
                 for r, s in zip(responses, checked)]
    if not batch:
        _write_history(args.out, predictor, ground[0], responses[0], band, 0)
        for line in report(predictor.signature, summaries[0], predictor.truncation_drift, spell=_common.flags,
                           band=band):
            print(line)
        print(f"wrote {args.out} ({ground.shape[1]} steps of {predictor.dt} s)")
        return 0
    for old in earlier:  # --overwrite: the summary first, so no summary names a history not of its batch
        old.unlink(missing_ok=True)
    width = len(str(len(rows)))
    names = [f"{n:0{width}d}.csv" for n in range(1, len(rows) + 1)]
    for n, (name, g, r) in enumerate(zip(names, ground, responses)):
        _write_history(args.out / HISTORIES_DIR / name, predictor, g, r, band, n)
    _write_summary(args.out / SUMMARY_FILE, predictor, rows, checked, summaries, names, band)
    exceeded = sum(bool(s.exceeded) for s in summaries)
    likely = "" if band is None else f", {int(band.likely_exceeded.sum())} by the band's upper bound"
    print(f"wrote {len(rows)} histories to {args.out / HISTORIES_DIR} and {args.out / SUMMARY_FILE}"
          + (f" ({exceeded} past the truncation drift {100 * predictor.truncation_drift:.3g} %{likely})"
             if predictor.truncation_drift is not None else ""))
    return 0


def _earlier_outputs(out: Path) -> list[Path]:
    """What an earlier batch wrote in ``out``: its summary, then its histories (``<n>.csv``)."""
    histories = out / HISTORIES_DIR
    numbered = sorted(p for p in histories.glob("*.csv") if p.stem.isdigit()) if histories.is_dir() else []
    return [p for p in (out / SUMMARY_FILE,) if p.is_file()] + numbered


def _check_out(out: Path, batch: bool, overwrite: bool) -> list[Path]:
    """The earlier batch's outputs in ``out`` that --overwrite replaces ([] if none); ValueError
    for a folder that holds some without --overwrite, a file as a batch's --out, or --overwrite
    without a batch."""
    if not batch:
        if overwrite:
            raise ValueError("--overwrite goes with --batch or --records (a folder of outputs); --record writes "
                             "the one file --out names")
        return []
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out} is a file; a batch writes a folder ({SUMMARY_FILE} and {HISTORIES_DIR}/)")
    earlier = _earlier_outputs(out)
    if earlier and not overwrite:
        raise ValueError(f"--out {out} holds an earlier batch's outputs ({len(earlier)} files: {SUMMARY_FILE}, "
                         f"{HISTORIES_DIR}/<n>.csv); pass --overwrite to replace them (nothing else in it is touched) "
                         "or give another folder")
    return earlier


def _known(value) -> float | None:
    """A band's value for the summary: None (an empty cell) where it is unknown (NaN)."""
    return None if value != value else float(value)


def _text_cell(text: str) -> str:
    """A text cell of the summary, with a leading ``'`` when a spreadsheet would run it (`FORMULA_STARTS`)."""
    return f"'{text}" if text.startswith(FORMULA_STARTS) else text


def _write_history(path: Path, predictor, ground, responses, band=None, index: int = 0) -> None:
    """CSV: time_s, ground_acceleration_m_s2 and one column per response (`response_columns`),
    each followed by its band's ``<response>_lo`` and ``<response>_hi`` (the ``index``-th of ``band``)."""
    import numpy as np

    from mcgru.prediction.predictor import response_columns

    names, columns = [], []
    for r, name in enumerate(response_columns(predictor.signature)):
        names.append(name)
        columns.append(responses[:, r])
        if band is not None:
            names += [f"{name}_lo", f"{name}_hi"]
            columns += [band.lower[index, :, r], band.upper[index, :, r]]
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savetxt(path, np.column_stack([np.arange(len(ground)) * predictor.dt, ground, *columns]), delimiter=",",
               header=",".join(["time_s", "ground_acceleration_m_s2", *names]), comments="")


def _write_summary(path: Path, predictor, rows: list[Row], structures, summaries, histories: list[str],
                   band=None) -> None:
    """One line per row: its number, record, PGA (g), structure (as given, and the derived
    features), peak and residual of every response, peak and residual drift (ratios), whether
    the peak drift passes the case's truncation drift, and its history's file; with a ``band``
    each peak's and the peak drift's band (``_lo``, ``_hi``), the probability of passing the
    truncation drift, whether the band's upper bound passes it, and the out-of-range score. Written whole: a
    temporary file renamed over ``path`` (`mcgru.data.cache.paths.write_atomic`); text cells
    neutralised (`_text_cell`), numbers as they are."""
    import csv
    import io

    from mcgru.data.cache.paths import write_atomic
    from mcgru.prediction.predictor import response_columns

    signature = predictor.signature
    given = list(rows[0].given)
    derived = [name for name in signature.feature_names if name not in given]
    columns = response_columns(signature)
    kinds = ("peak_{}", "peak_{}_lo", "peak_{}_hi", "residual_{}") if band is not None else ("peak_{}", "residual_{}")
    header = ["row", RECORD_COLUMN, "pga_g", *given, *derived, *[kind.format(c) for c in columns for kind in kinds]]
    if signature.drifts:
        header += ["peak_drift", *(["peak_drift_lo", "peak_drift_hi"] if band is not None else []),
                   "residual_drift", "exceeds_truncation_drift"]
        header += ["exceedance_probability", "likely_exceeds_truncation_drift"] if band is not None else []
    header += ["novelty"] if band is not None else []
    text = io.StringIO()
    writer = csv.writer(text)
    writer.writerow([*header, "history"])
    for n, (row, structure, summary, history) in enumerate(zip(rows, structures, summaries, histories), start=1):
        i = n - 1
        per_response = ([summary.peak, band.peak_lower[i], band.peak_upper[i], summary.residual] if band is not None
                        else [summary.peak, summary.residual])
        values = [n, row.record, row.pga, *(row.given[k] for k in given), *(structure.features[k] for k in derived),
                  *[float(v) for group in zip(*per_response) for v in group]]
        if signature.drifts:
            drift_band = [] if band is None else [_known(band.peak_drift_lower[i]), _known(band.peak_drift_upper[i])]
            values += [summary.peak_drift, *drift_band, summary.residual_drift, summary.exceeded]
            values += [] if band is None else [_known(band.exceedance_probability[i]), bool(band.likely_exceeded[i])]
        values += [] if band is None else [float(band.novelty[i])]
        writer.writerow([*("" if v is None else f"{v:.10g}" if isinstance(v, float) else
                           _text_cell(v) if isinstance(v, str) else v for v in values), f"{HISTORIES_DIR}/{history}"])
    write_atomic(path, text.getvalue())
