"""`mcgru train`: train a model on a case and log one MLflow run."""

from __future__ import annotations

import sys

from mcgru.cli import _common
from mcgru.data.cases import CASES, PRESETS
from mcgru.models import MODEL_NAMES


def register(subparsers) -> None:
    train = subparsers.add_parser("train", description="Train MODEL on CASE and log one MLflow run.")
    train.add_argument("case", choices=CASES)
    _common.config_arguments(train)
    train.add_argument("--model", default="mcgru", choices=MODEL_NAMES)
    train.add_argument("--tuned", nargs="?", const=True, default=False, choices=PRESETS, metavar="STUDY_PRESET",
                       help="apply the best parameters of `mcgru tune`, <home>/tuned/<case>-<model>-<preset>.yaml "
                            "of the study on --preset, or on STUDY_PRESET (e.g. --tuned quick)")
    train.add_argument("--resume", metavar="RUN_ID",
                       help="continue an interrupted run from its last checkpoint, same run")
    train.add_argument("--continue-finished", action="store_true",
                       help="with --resume: continue a FINISHED run too (e.g. to a larger "
                            "--max-epochs); it is tested and logged again (refused otherwise)")
    train.set_defaults(handler=_train)


def _train(args) -> int:
    from mcgru import tracking
    from mcgru.config import apply_overrides, print_config
    from mcgru.training import train

    config = _common.load(args, args.model)
    if args.continue_finished and not args.resume:
        raise ValueError("--continue-finished needs --resume RUN_ID")
    if args.resume:
        stored = tracking.run_config(tracking.Store.from_config(config), args.resume)
        if (stored.case, stored.model.name) != (args.case, args.model):
            raise ValueError(f"run {args.resume} trained {stored.model.name} on "
                             f"{stored.case}, not {args.model} on {args.case}")
        config = apply_overrides(stored, _common.overrides(args))
    if args.print_config:
        print(print_config(config), end="")
        return 0
    try:
        metrics = train(config, resume_run_id=args.resume, continue_finished=args.continue_finished)
    except FloatingPointError as err:  # non-finite loss before any checkpoint
        print(f"mcgru train: error: {err}", file=sys.stderr)
        return 1
    if metrics:  # {} on DDP ranks > 0
        _common.print_metrics(metrics)
        store = tracking.Store.from_config(config)
        experiment_id = store.client().get_run(metrics["run_id"]).info.experiment_id
        print(f"in the MLflow UI (make ui): {tracking.ui_url(store.tracking_uri, experiment_id, metrics['run_id'])}",
              file=sys.stderr)
    return 0
