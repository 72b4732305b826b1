"""Per-floor R² of frame runs: each test frame's (the run's test/subsets.csv) and pooled over the
in-range test frames test/1-4 (the run's test/predictions.npz against the dataset's responses,
over their valid steps): the figures of docs/frame.md. Nothing is logged.

    .venv/bin/python scripts/frame_floors.py RUN_ID [RUN_ID ...] [--data data/frame-paper-<hash>.h5]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import h5py
import numpy as np
import pandas as pd

from mcgru.platform import home

IN_RANGE = ("test/1", "test/2", "test/3", "test/4")


def run_folder(run_id: str) -> Path:
    """The test artifacts of the run whose id starts with ``run_id`` in the home's store."""
    found = sorted(home.store_folder().glob(f"artifacts/mcgru/{run_id}*/artifacts/test"))
    if len(found) != 1:
        raise SystemExit(f"{run_id}: {len(found)} runs of the store {home.store_folder()} match; give more of the id")
    return found[0]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+")
    parser.add_argument("--data", type=Path, help="the frame's paper dataset (default: the one in <home>/data)")
    args = parser.parse_args()
    data = args.data or next(iter(sorted(home.data_dir().glob("frame-paper-*.h5"))), None)
    if data is None:
        raise SystemExit("no frame-paper-*.h5 in the home's data folder: make data CASE=frame, or --data")
    with h5py.File(data, "r") as file:
        truth, valid_steps = file["test/responses"][:], file["test/valid_steps"][:]
    for run_id in args.runs:
        folder = run_folder(run_id)
        table = pd.read_csv(folder / "subsets.csv").sort_values("name")
        print(run_id)
        print(table[["name", "floor_1/r2", "floor_2/r2", "floor_3/r2", "r2"]].to_string(
            index=False, float_format=lambda v: f"{v:.3f}"))
        predictions = np.load(folder / "predictions.npz")
        ids = table.set_index("name")["structure_id"]
        rows = np.isin(predictions["structure_id"], [ids[name] for name in IN_RANGE])
        steps = np.arange(truth.shape[1])[None] < valid_steps[rows][:, None]  # [N, T]
        y, p = truth[rows][steps], predictions["prediction"][rows][steps]  # [valid steps, floors]
        r2 = 1 - ((y - p) ** 2).sum(0) / ((y - y.mean(0)) ** 2).sum(0)
        print("pooled over test/1-4, floors 1 / 2 / 3:", " / ".join(f"{v:.3f}" for v in r2))


if __name__ == "__main__":
    main()
