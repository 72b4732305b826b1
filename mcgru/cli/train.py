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

    config = _common.config_of(args, args.model)
    if args.tuned:
        _say_if_the_default_won(args)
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
    return _print_result(config, metrics) if metrics else 0  # {} on DDP ranks > 0


def _say_if_the_default_won(args) -> None:
    """Say so on stderr when the tuned config read is the default's (its study found nothing
    better at the target)."""
    from mcgru.config import TUNED_DEFAULT_WINS, tuned_config

    path = tuned_config(args.case, args.model, args.preset if args.tuned is True else args.tuned)
    first = path.read_text().partition("\n")[0]
    if first.startswith(TUNED_DEFAULT_WINS):
        print(f"mcgru train: {path}: the study's default beat every tuned configuration at its target "
              f"({first.removeprefix('# ').rstrip('.')}); training the default", file=sys.stderr)


def _print_result(config, metrics: dict) -> int:
    """The run id, the metrics with their units, both copies of the checkpoint (the local file
    and the run's artifact) and the run's address in the MLflow UI of the store it went to;
    0, or 1 where the run is not complete in its store (the training said what it lacks)."""
    from mcgru import tracking
    from mcgru.data.cases import signature
    from mcgru.evaluation.metrics import metric_lines
    from mcgru.platform import masking
    from mcgru.tracking import outbox
    from mcgru.training import exported_checkpoint

    run_id = metrics["run_id"]
    store = tracking.Store.from_config(config)
    scores = {key: value for key, value in metrics.items() if key != "run_id"}
    print("\n".join(metric_lines({"run_id": run_id, **scores}, signature(config.case))))
    print(f"{'checkpoint':18s} {exported_checkpoint(store.checkpoint_dir / run_id)}")
    if outbox.Outbox.load(store.checkpoint_dir / run_id) is not None:  # the message above says what and why
        print(f"{'run artifact':18s} not logged yet")
        return 1
    run = store.client().get_run(run_id)
    print(masking.masked(f"{'run artifact':18s} {run.info.artifact_uri}/{tracking.CHECKPOINT_ARTIFACT}"))
    print(tracking.ui_hint(store, run.info.experiment_id, run_id), file=sys.stderr)
    return 0
