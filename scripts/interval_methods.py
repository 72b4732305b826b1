"""The band methods side by side on one trained run (mcgru.evaluation.intervals, docs/intervals.md).

For each method of `mcgru.config.INTERVAL_METHODS`: its calibration on the validation structures
(and what that costs), the coverage of each validation structure when the band is calibrated on
the others (leave one structure out: how well a method holds on a structure it was not
calibrated on, from validation data alone: what chooses the default), and the scores of every
test structure (coverage, peak coverage, drift coverage, width relative to the response's RMS,
the out-of-range score, R²). Nothing is logged.

    .venv/bin/python scripts/interval_methods.py RUN_ID [--ground-motions nearfield] [--level 0.9]
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import numpy as np
from scipy.stats import spearmanr

from mcgru.config import INTERVAL_METHODS, validate
from mcgru.evaluation import evaluate
from mcgru.evaluation.intervals import calibrate, suffix
from mcgru.evaluation.reports import subset_table
from mcgru.evaluation.scoring import training_structures
from mcgru.surrogate import checkpoints
from mcgru.tracking import checkpoint_source
from mcgru.training import datamodule


def part(evaluation, samples: np.ndarray):
    """The `Evaluation` of ``samples`` [N] bool alone."""
    fields = {f.name: getattr(evaluation, f.name)[samples] for f in dataclasses.fields(evaluation)
              if isinstance(getattr(evaluation, f.name), np.ndarray)}
    return dataclasses.replace(evaluation, metrics={}, **fields)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("source")
    parser.add_argument("--ground-motions", default="farfield")
    parser.add_argument("--level", type=float, default=0.9)
    args = parser.parse_args()
    path, _, _ = checkpoint_source(args.source, None)
    module = checkpoints.load_module(path)
    config = validate(module.hparams.config)
    dm = datamodule(config, scalers=module.scalers, ground_motion_set=args.ground_motions)
    dm.prepare_data()
    dm.setup()
    started = time.perf_counter()
    validation = evaluate(module, [dm.val_dataloader()], prefix="val", bands=False)
    val_seconds = time.perf_counter() - started
    points, inputs, pga_range = training_structures(dm)
    test = evaluate(module, dm, prefix="test", bands=False)
    tag = suffix(args.level)
    rms = np.sqrt(np.nanmean(test.target ** 2))
    print(f"validation pass {val_seconds:.1f} s ({len(validation.pga)} samples), level {args.level}")
    for method in INTERVAL_METHODS:
        started = time.perf_counter()
        calibration = calibrate(validation, points, pga_range, dt=dm.dt, method=method, level=args.level,
                                train_inputs=inputs)
        seconds = time.perf_counter() - started
        held_out = []
        for structure in np.unique(validation.structure_id) if len(np.unique(validation.structure_id)) > 1 else ():
            others = calibrate(part(validation, validation.structure_id != structure), points, pga_range,
                               dt=dm.dt, method=method, level=args.level, train_inputs=inputs)
            one = part(validation, validation.structure_id == structure)
            held_out.append(one.calibrate(others, "val")[f"val/coverage_{tag}"])
        print(f"\n{method}: calibration {seconds:.1f} s after the validation pass; validation, each structure "
              f"calibrated on the others: coverage {min(held_out, default=np.nan):.3f}-"
              f"{max(held_out, default=np.nan):.3f} (mean {np.mean(held_out or [np.nan]):.3f}, "
              f"{len(held_out)} structures)")
        test.calibrate(calibration, "test")
        table = subset_table(test, dm.structure_table("test")).sort_values("structure_id")
        columns = ["name", "label", "novelty_mean", "r2", f"coverage_{tag}", f"peak_coverage_{tag}", f"width_{tag}"]
        columns += [c for c in (f"drift_coverage_{tag}", f"band{tag}_exceed_recall", f"band{tag}_exceed_precision",
                                "exceed_recall", "exceed_precision") if c in table]
        table = table[columns].copy()
        table[f"width_{tag}"] = table[f"width_{tag}"] / rms
        table = table.rename(columns={f"width_{tag}": f"width_{tag}/rms"})
        print(table.to_string(index=False, float_format=lambda v: f"{v:.3f}"))
        rho = spearmanr(table["novelty_mean"], table["r2"]).statistic
        print(f"Spearman rho(out-of-range score, R²) over the {len(table)} test structures: {rho:.3f}")
        print("pooled: " + ", ".join(f"{k.split('/', 1)[1]} {v:.3f}" for k, v in test.metrics.items()
                                      if any(s in k for s in ("coverage", "exceed_recall", "exceed_precision"))))


if __name__ == "__main__":
    main()
