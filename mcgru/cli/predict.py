"""`mcgru predict`: the response histories of a structure under a record, from a trained model.

The structure is given in its own terms, the inputs of the simulator the model was trained on
(``--height 1.6 --axial-ratio 0.38`` for the column, or ``--input height=1.6``), whose features
are derived as the dataset derived them; or directly by the network's features (``--mass``,
``--stiffness``). Both are checked against the model's training ranges.
"""

from __future__ import annotations

import sys
from pathlib import Path

from mcgru.cli import _common


def register(subparsers) -> None:
    predict = subparsers.add_parser(
        "predict",
        description="Predict every response history of a structure, given by the inputs of the "
                    "model's simulator (e.g. --height and --axial-ratio for the column) or by the "
                    "network's features (e.g. --mass and --stiffness), under a PEER .AT2 record (or a "
                    "record id) scaled to --pga; writes CSV (time_s, ground_acceleration_m_s2, one "
                    "column per response) and prints each response's peak and residual, and the drift.")
    predict.add_argument("source", metavar="CHECKPOINT",
                         help="a checkpoint (best.pt, or a run's Lightning .ckpt) or a RUN_ID")
    predict.add_argument("--record", required=True,
                         help="a PEER NGA .AT2 file or a record id such as farfield/12a (see `mcgru records`)")
    predict.add_argument("--pga", required=True, type=float, help="peak ground acceleration (g)")
    predict.add_argument("--out", required=True, type=Path, help="CSV file to write")
    predict.add_argument("--allow-extrapolation", action="store_true",
                         help="predict even outside the training ranges (with a warning)")
    _common.tracking_arguments(predict)
    _common.structure_arguments(predict, ("inputs", "features"))
    predict.set_defaults(handler=_predict)


def features_of(signature, given: dict[str, float]) -> tuple[dict[str, float] | None, dict[str, float]]:
    """(inputs or None, features) of a structure given by the simulator's inputs (the features
    derived as the dataset derived them) or by the network's features; ValueError naming what
    is missing or unknown and the two valid sets of flags otherwise."""
    import numpy as np

    from mcgru import simulate

    if set(given) == set(signature.input_names):
        inputs = signature.check_inputs(given)
        derived = simulate.get(signature.simulator).features_of(
            {name: np.array([value]) for name, value in inputs.items()}, signature.model_options)[0]
        return inputs, dict(zip(signature.feature_names, map(float, derived)))
    if set(given) == set(signature.feature_names):
        return None, dict(given)
    raise ValueError(f"the model takes a structure by its inputs {_common.flags(signature.input_names)} "
                     f"or by its features {_common.flags(signature.feature_names)} (or --input NAME=VALUE), "
                     f"got {_common.flags(given)}")


def out_of_range(module, inputs: dict | None, features: dict, pga: float) -> list[str]:
    """What lies outside the training ranges: the inputs (when given), the features not among
    them, the PGA."""
    from mcgru import checkpoints

    signature, ranges = module.signature, module.ranges()
    units = {q.name: q.unit for q in (*signature.inputs, *signature.features)} | {"pga": "g"}
    problems = []
    if inputs is not None:
        problems += checkpoints.outside_training(ranges["inputs"], inputs, units)
    problems += checkpoints.outside_training(
        ranges["features"], {k: v for k, v in features.items() if k not in (inputs or {})}, units)
    return problems + checkpoints.outside_training({"pga": ranges["pga"]}, {"pga": pga}, units)


def report(signature, responses, inputs: dict | None, features: dict, dt: float) -> list[str]:
    """One line per response (peak |x| and residual, in its unit), and the drift's (in %)."""
    import numpy as np

    from mcgru.data.cache.summary import RESIDUAL_WINDOW_S

    window = max(1, round(RESIDUAL_WINDOW_S / dt))
    peak, residual = np.abs(responses).max(axis=0), np.abs(responses[-window:].mean(axis=0))  # [R]
    lines = [f"{r.name}: peak |x| {peak[i]:.4g} {r.unit}, residual {residual[i]:.4g} {r.unit}"
             for i, r in enumerate(signature.responses)]
    if signature.drifts:
        known = {**features, **(inputs or {})}
        lengths = {d.length: known.get(d.length) for d in signature.drifts}
        labels = ", ".join(d.label for d in signature.drifts)
        if None in lengths.values():
            lines.append(f"drift: give the inputs ({_common.flags(signature.input_names)}) to see {labels}")
        else:
            drift = signature.drift_histories(responses, lengths)  # [T, D]
            peak_drift = np.abs(drift).max()
            residual_drift = np.abs(drift[-window:].mean(axis=0)).max()
            lines.append(f"drift ({labels}): peak {100 * peak_drift:.3g} %, residual {100 * residual_drift:.3g} %")
    return lines


def _predict(args) -> int:
    import numpy as np

    from mcgru import checkpoints
    from mcgru.cli.data import load_record, response_columns
    from mcgru.evaluation import predict
    from mcgru.groundmotions import DT

    if not (np.isfinite(args.pga) and args.pga > 0):
        raise ValueError(f"--pga must be a finite number > 0, got {args.pga!r}")
    given = _common.structure_values(args)
    path, _, _ = _common.checkpoint_source(args.source, _common.tracking_uri(args))
    module = checkpoints.load(path)
    signature = module.signature
    inputs, features = features_of(signature, given)
    problems = out_of_range(module, inputs, features, args.pga)
    if problems and not args.allow_extrapolation:
        raise ValueError("; ".join(problems) + " (the model was not trained there; pass "
                         "--allow-extrapolation to predict anyway)")
    for problem in problems:
        print(f"mcgru predict: warning: extrapolating: {problem}", file=sys.stderr)
    unit_record, _ = load_record(args.record)  # [T] m/s² at 1 g, prepared at DT
    ground = unit_record * args.pga  # [T] m/s² at the requested PGA
    vector = np.array([[features[name] for name in signature.feature_names]])  # [1, F]
    responses = predict(module, ground[None], vector, accelerator="cpu")[0]  # [T, R]
    args.out.parent.mkdir(parents=True, exist_ok=True)
    np.savetxt(args.out, np.column_stack([np.arange(len(ground)) * DT, ground, responses]), delimiter=",",
               header=",".join(["time_s", "ground_acceleration_m_s2", *response_columns(signature)]), comments="")
    for line in report(signature, responses, inputs, features, DT):
        print(line)
    print(f"wrote {args.out} ({len(ground)} steps of {DT} s)")
    return 0
