"""`mcgru records`: the FEMA P695 records with their metadata and, for the far-field set, their split."""

from __future__ import annotations

import argparse

from mcgru.data import groundmotions
from mcgru.platform import resources

_COLUMNS = (  # header, metadata key, format
    ("id", "id", "{}"),
    ("split", "split", "{}"),
    ("earthquake", "earthquake", "{}"),
    ("year", "year", "{}"),
    ("M", "magnitude", "{:.1f}"),
    ("station", "station", "{}"),
    ("component", "component_name", "{}"),
    ("dt [s]", "original_dt", "{:g}"),
    ("length [s]", "original_duration_s", "{:.1f}"),
    ("PGA [g]", "original_pga_g", "{:.3f}"),
    ("window from [s]", "window_start_s", "{:.2f}"),
)


def register(subparsers) -> None:
    parser = subparsers.add_parser(
        "records",
        description=__doc__,
    )
    parser.add_argument(
        "--set",
        dest="record_set",
        choices=groundmotions.SETS,
        default="farfield",
        help="record set (default: farfield)",
    )
    parser.set_defaults(handler=run)


def _split_of(record_set: str) -> dict[str, str]:
    """Component id -> split name; empty for the near-field sets, which are test-only."""
    if record_set != "farfield":
        return {}
    return {i: name for name, ids in groundmotions.load_split(record_set).items() for i in ids}


def run(args: argparse.Namespace) -> int:
    prepared = groundmotions.load_set(args.record_set)
    split_of = _split_of(args.record_set)
    no_split = "unused" if split_of else "-"
    rows = [
        [fmt.format({**meta, "split": split_of.get(meta["id"], no_split)}[key]) for _, key, fmt in _COLUMNS]
        for meta in prepared.metadata
    ]
    headers = [header for header, _, _ in _COLUMNS]
    widths = [max(len(cell) for cell in column) for column in zip(headers, *rows)]
    for line in [headers, ["-" * w for w in widths], *rows]:
        print("  ".join(cell.ljust(w) for cell, w in zip(line, widths)).rstrip())
    print(
        f"\n{len(rows)} components; prepared as {prepared.acceleration.shape[1]} steps at "
        f"dt = {prepared.dt} s, PGA = 1 g ('window from' = start of the 30 s in the original record)"
    )
    if split_of:
        counts = {name: list(split_of.values()).count(name) for name in groundmotions.SPLIT_SIZES}
        unused = len(rows) - len(split_of)
        print(
            "split by station pair ("
            + ", ".join(f"{name} {n}" for name, n in counts.items())
            + f", unused {unused}) from {resources.config_path('records.yaml')}"
        )
    else:
        print("near-field sets are an out-of-distribution test set: all records are test records")
    return 0
