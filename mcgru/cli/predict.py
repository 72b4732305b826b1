"""`mcgru predict`: the displacement history of a structure under a record, from a trained model."""

from __future__ import annotations

import sys
from pathlib import Path

from mcgru.cli import _common


def register(subparsers) -> None:
    predict = subparsers.add_parser(
        "predict", help="predict the displacement of a structure under your own .AT2 record",
        description="Predict the displacement history of a structure (mass, stiffness) under a "
                    "PEER .AT2 record (or a record id) scaled to --pga; writes CSV (time_s, "
                    "ground_acceleration_m_s2, displacement_m).")
    predict.add_argument("source", metavar="CHECKPOINT",
                         help="a checkpoint (best.pt, or a run's Lightning .ckpt) or a RUN_ID")
    predict.add_argument("--record", required=True,
                         help="a PEER NGA .AT2 file or a record id such as farfield/12a (see `mcgru records`)")
    predict.add_argument("--pga", required=True, type=float, help="peak ground acceleration (g)")
    predict.add_argument("--mass", required=True, type=float, help="kg")
    predict.add_argument("--stiffness", required=True, type=float, help="N/m")
    predict.add_argument("--out", required=True, type=Path, help="CSV file to write")
    predict.add_argument("--allow-extrapolation", action="store_true",
                         help="predict even outside the training ranges (with a warning)")
    _common.tracking_arguments(predict)
    predict.set_defaults(handler=_predict)


def _predict(args) -> int:
    import numpy as np

    from mcgru import checkpoints
    from mcgru.cli.data import load_record
    from mcgru.evaluation import predict
    from mcgru.groundmotions import DT

    for name in ("pga", "mass", "stiffness"):
        if not (np.isfinite(getattr(args, name)) and getattr(args, name) > 0):
            raise ValueError(f"--{name} must be a finite number > 0, got {getattr(args, name)!r}")
    path, _, _ = _common.checkpoint_source(args.source, _common.tracking_uri(args))
    module = checkpoints.load(path)
    problems = checkpoints.outside_training(module.ranges(), mass=args.mass, stiffness=args.stiffness,
                                            pga=args.pga)
    if problems and not args.allow_extrapolation:
        raise ValueError("; ".join(problems) + " (the model was not trained there; pass "
                         "--allow-extrapolation to predict anyway)")
    for problem in problems:
        print(f"mcgru predict: warning: extrapolating: {problem}", file=sys.stderr)
    unit_record, _ = load_record(args.record)  # [T] m/s² at 1 g, prepared at DT
    ground = unit_record * args.pga  # [T] m/s² at the requested PGA
    displacement = predict(module, ground[None], np.array([[args.mass, args.stiffness]]), accelerator="cpu")[0]
    args.out.parent.mkdir(parents=True, exist_ok=True)
    np.savetxt(args.out, np.column_stack([np.arange(len(ground)) * DT, ground, displacement]),
               delimiter=",", header="time_s,ground_acceleration_m_s2,displacement_m", comments="")
    print(f"wrote {args.out} ({len(ground)} steps of {DT} s)")
    return 0
