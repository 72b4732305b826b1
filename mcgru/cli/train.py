"""`mcgru train | evaluate | predict | compare`: training runs, re-evaluation, prediction of a
user's own record, and the paper's GRU/LSTM vs MC-GRU comparison."""

from __future__ import annotations

import sys
from pathlib import Path

import yaml

from mcgru.data.cases import CASES, GROUND_MOTION_SETS, PRESETS
from mcgru.models import MODELS

TRAINER_FLAGS = ("devices", "strategy", "accelerator", "precision", "max_epochs")
"""Lightning Trainer flags passed through as `trainer.<flag>` overrides."""


def register(subparsers) -> None:
    train = subparsers.add_parser("train", help="train a model and log one MLflow run",
                                  description="Train MODEL on CASE and log one MLflow run.")
    train.add_argument("case", choices=CASES)
    _config_arguments(train)
    train.add_argument("--model", default="mcgru", choices=tuple(MODELS))
    train.add_argument("--tuned", action="store_true",
                       help="apply configs/tuned/<case>-<model>.yaml (from `mcgru tune`)")
    train.add_argument("--resume", metavar="RUN_ID",
                       help="continue an interrupted run from its last checkpoint, same run")
    train.add_argument("--continue-finished", action="store_true",
                       help="with --resume: continue a FINISHED run too (e.g. to a larger "
                            "--max-epochs); it is tested and logged again (refused otherwise)")
    train.set_defaults(handler=_train)

    compare = subparsers.add_parser(
        "compare", help="GRU/LSTM on the fixed structure vs MC-GRU (paper Tables 6, 12)",
        description="Train gru/lstm on the case's fixed structure and mcgru, gru_static, "
                    "lstm_static on the training structures; score all on the fixed structure's "
                    "test records; one parent MLflow run with a child per model.")
    compare.add_argument("case", choices=CASES)
    _config_arguments(compare)
    compare.add_argument("--models", nargs="+", choices=tuple(MODELS), help="default: all five")
    compare.add_argument("--fixed-structure", help="default: the case's first (baseline)")
    compare.set_defaults(handler=_compare)

    evaluate = subparsers.add_parser(
        "evaluate", help="re-evaluate a trained model on a test set",
        description="Score a run's (or a checkpoint file's) model on a test set; with a RUN_ID "
                    "the metrics and tables are logged to that run under <set>/.")
    evaluate.add_argument("source", metavar="RUN_ID_OR_CHECKPOINT")
    evaluate.add_argument("--ground-motions", default="farfield", choices=GROUND_MOTION_SETS,
                          help="nearfield: the out-of-distribution near-field records")
    evaluate.add_argument("--tracking-uri", help="default: the training config's store")
    evaluate.set_defaults(handler=_evaluate)

    predict = subparsers.add_parser(
        "predict", help="predict the displacement of a structure under your own .AT2 record",
        description="Predict the displacement history of a structure (mass, stiffness) under a "
                    "PEER .AT2 record scaled to --pga; writes CSV (time_s, "
                    "ground_acceleration_m_s2, displacement_m).")
    predict.add_argument("source", metavar="CHECKPOINT", help="best.pt file or a RUN_ID")
    predict.add_argument("--record", required=True,
                         help="a PEER NGA .AT2 file or a record id such as farfield/12a (see `mcgru records`)")
    predict.add_argument("--pga", required=True, type=float, help="peak ground acceleration (g)")
    predict.add_argument("--mass", required=True, type=float, help="kg")
    predict.add_argument("--stiffness", required=True, type=float, help="N/m")
    predict.add_argument("--out", required=True, type=Path, help="CSV file to write")
    predict.add_argument("--allow-extrapolation", action="store_true",
                         help="predict even outside the training ranges (with a warning)")
    predict.add_argument("--tracking-uri", help="store of RUN_ID (default: the config's)")
    predict.set_defaults(handler=_predict)


def _config_arguments(parser) -> None:
    parser.add_argument("--preset", default="paper", choices=PRESETS)
    parser.add_argument("--set", dest="overrides", action="append", default=[],
                        metavar="KEY=VALUE", help="config override, e.g. optim.lr=3e-4 (repeatable)")
    for key in TRAINER_FLAGS:
        parser.add_argument(f"--{key.replace('_', '-')}", dest=key,
                            help=f"Lightning Trainer's {key} (= --set trainer.{key}=...)")


def _overrides(args) -> list[str]:
    flags = [f"trainer.{key}={value}" for key in TRAINER_FLAGS
             if (value := getattr(args, key)) is not None]
    return [*args.overrides, *flags]


def _print_metrics(metrics: dict) -> None:
    for key, value in metrics.items():
        print(f"{key:18s} {value:.6g}" if isinstance(value, float) else f"{key:18s} {value}")


def _train(args) -> int:
    from mcgru import tracking
    from mcgru.config import apply_overrides, load_config, validate
    from mcgru.training import train

    config = load_config(args.case, args.model, args.preset, _overrides(args), tuned=args.tuned)
    if args.continue_finished and not args.resume:
        raise ValueError("--continue-finished needs --resume RUN_ID")
    if args.resume:
        stored = tracking.run_config(tracking.Store.from_config(config), args.resume)
        if (stored["case"], stored["model"]["name"]) != (args.case, args.model):
            raise ValueError(f"run {args.resume} trained {stored['model']['name']} on "
                             f"{stored['case']}, not {args.model} on {args.case}")
        config = validate(apply_overrides(stored, _overrides(args)))
    try:
        metrics = train(config, resume_run_id=args.resume, continue_finished=args.continue_finished)
    except FloatingPointError as err:  # non-finite loss before any checkpoint
        print(f"mcgru train: error: {err}", file=sys.stderr)
        return 1
    if metrics:  # {} on DDP ranks > 0
        _print_metrics(metrics)
    return 0


def _compare(args) -> int:
    from mcgru.comparison import FIXED_STRUCTURE_MODELS, GENERALISING_MODELS, compare

    table = compare(args.case, args.preset, overrides=_overrides(args),
                    models=tuple(args.models or FIXED_STRUCTURE_MODELS + GENERALISING_MODELS),
                    fixed_structure=args.fixed_structure)
    print(table.drop(columns="run_id").to_string(index=False, float_format="%.4g"))
    return 0


def _checkpoint(source: str, tracking_uri: str | None) -> tuple[Path, str | None, object]:
    """(local checkpoint path, run id or None, store) of a checkpoint file or a run id."""
    from mcgru import tracking
    from mcgru import resources

    defaults = yaml.safe_load((resources.config_path("train.yaml")).read_text())
    if tracking_uri:
        defaults["tracking"]["tracking_uri"] = tracking_uri
    store = tracking.Store.from_config(defaults)
    if Path(source).is_file():
        return Path(source), None, store
    if Path(source).is_dir():
        raise ValueError(f"{source} is a directory, not a checkpoint file or a run id")
    uri = store.tracking_uri
    no_store = uri.startswith("sqlite:///") and not Path(uri.removeprefix("sqlite:///")).is_file()
    if no_store or not _run_exists(store, source):
        raise ValueError(f"{source}: no such checkpoint file, and no run with that id in {uri}")
    return tracking.download(store, source, tracking.CHECKPOINT_ARTIFACT), source, store


def _run_exists(store, run_id: str) -> bool:
    from mlflow.exceptions import MlflowException

    try:
        store.client().get_run(run_id)
    except MlflowException:
        return False
    return True


def _evaluate(args) -> int:
    from mcgru.evaluation import evaluate, load_checkpoint, pick_device
    from mcgru.training import datamodule

    path, run_id, store = _checkpoint(args.source, args.tracking_uri)
    network, config, scalers = load_checkpoint(path)
    dm = datamodule(config, scalers=scalers, ground_motion_set=args.ground_motions)
    dm.prepare_data()
    dm.setup("test")
    evaluation = evaluate(network, dm.test_dataloader(), scalers, prefix=args.ground_motions,
                          device=pick_device(config["trainer"]["accelerator"]))
    if run_id is not None:
        _log_evaluation_once(store.client(), run_id, evaluation, dm, path, args.ground_motions)
    _print_metrics(evaluation.metrics)
    return 0


def _log_evaluation_once(client, run_id: str, evaluation, dm, checkpoint: Path, folder: str) -> None:
    """Log an evaluation into run `run_id` under `folder`/ unless the run holds this very one.

    The run's tag `mcgru.evaluation.<folder>` records what was evaluated (checkpoint sha256 and
    test dataset file, whose name holds its hash): the same again logs nothing (the metrics would
    repeat in their history and MLflow's `log_table` would append the rows again); a different
    one (a continued run's new checkpoint, a rebuilt dataset) replaces the folder's artifacts and
    logs its metrics as the latest values.
    """
    import hashlib

    from mcgru import tracking

    digest = hashlib.sha256(checkpoint.read_bytes()).hexdigest()
    fingerprint = f"{digest[:16]} {dm.test_dataset_path.name}"
    tag = f"mcgru.evaluation.{folder}"
    if client.get_run(run_id).data.tags.get(tag) == fingerprint:
        print(f"run {run_id} already holds this evaluation under {folder}/ (same checkpoint and data): "
              "not logged again", file=sys.stderr)
        return
    if tracking.delete_artifacts(client, run_id, folder):
        print(f"replacing the earlier evaluation under {folder}/ of run {run_id}", file=sys.stderr)
    tracking.log_evaluation(client, run_id, evaluation, dm.structure_table("test"), folder=folder)
    client.set_tag(run_id, tag, fingerprint)


def _predict(args) -> int:
    import numpy as np

    from mcgru.cli.data import _load_record
    from mcgru.evaluation import load_checkpoint, outside_training, predict_response, read_checkpoint
    from mcgru.groundmotions import DT

    for name in ("pga", "mass", "stiffness"):
        if not (np.isfinite(getattr(args, name)) and getattr(args, name) > 0):
            raise ValueError(f"--{name} must be a finite number > 0, got {getattr(args, name)!r}")
    path, _, _ = _checkpoint(args.source, args.tracking_uri)
    problems = outside_training(read_checkpoint(path)["train_ranges"], mass=args.mass,
                                stiffness=args.stiffness, pga=args.pga)
    if problems and not args.allow_extrapolation:
        raise ValueError("; ".join(problems) + " (the model was not trained there; pass "
                         "--allow-extrapolation to predict anyway)")
    for problem in problems:
        print(f"mcgru predict: warning: extrapolating: {problem}", file=sys.stderr)
    unit_record, _ = _load_record(args.record)  # [T] m/s² at 1 g, prepared at DT
    ground = unit_record * args.pga  # [T] m/s² at the requested PGA
    network, _, scalers = load_checkpoint(path)
    displacement = predict_response(network, scalers, ground[None],
                                    np.array([[args.mass, args.stiffness]]))[0]
    args.out.parent.mkdir(parents=True, exist_ok=True)
    np.savetxt(args.out, np.column_stack([np.arange(len(ground)) * DT, ground, displacement]),
               delimiter=",", header="time_s,ground_acceleration_m_s2,displacement_m", comments="")
    print(f"wrote {args.out} ({len(ground)} steps of {DT} s)")
    return 0
