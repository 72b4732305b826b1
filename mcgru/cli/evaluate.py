"""`mcgru evaluate`: score a trained model (a run or a checkpoint file) on a test set."""

from __future__ import annotations

import hashlib
import sys
from pathlib import Path

from mcgru.cli import _common
from mcgru.data.cases import GROUND_MOTION_SETS


def register(subparsers) -> None:
    evaluate = subparsers.add_parser(
        "evaluate",
        description="Score a run's (or a checkpoint file's) model on a test set; with a RUN_ID "
                    "the metrics and tables are logged to that run under <set>/.")
    evaluate.add_argument("source", metavar="RUN_ID_OR_CHECKPOINT")
    evaluate.add_argument("--ground-motions", default="farfield", choices=GROUND_MOTION_SETS,
                          help="nearfield: the out-of-distribution near-field records")
    evaluate.add_argument("--level", type=_common.band_level, metavar="L",
                          help="score the calibrated band at this nominal level in (0, 1) (default: the run's, "
                               "0.9 unless its intervals.level said otherwise)")
    _common.tracking_arguments(evaluate)
    evaluate.set_defaults(handler=_evaluate)


def _evaluate(args) -> int:
    from mcgru.config import validate
    from mcgru.evaluation import evaluate
    from mcgru.evaluation.metrics import metric_lines
    from mcgru.surrogate import checkpoints
    from mcgru.tracking import checkpoint_source
    from mcgru.training import calibrated_band, datamodule

    path, run_id, store = checkpoint_source(args.source, _common.tracking_uri(args))
    module = checkpoints.load_module(path)
    config = validate(module.hparams.config)
    if module.calibration is None:  # trained before bands: calibrated now, on its validation structures
        print(f"{path} carries no calibrated band: calibrating one on its validation structures", file=sys.stderr)
        module.calibration = calibrated_band(module, config)
    if args.level is not None:
        module.calibration.level = args.level
    dm = datamodule(config, scalers=module.scalers, ground_motion_set=args.ground_motions)
    dm.prepare_data()
    evaluation = evaluate(module, dm, prefix=args.ground_motions, accelerator=config.trainer.accelerator)
    if run_id is not None:
        _log_evaluation_once(store.client(), run_id, evaluation, dm, path, args.ground_motions)
    print("\n".join(metric_lines(evaluation.metrics, evaluation.signature)))
    return 0


def _log_evaluation_once(client, run_id: str, evaluation, dm, checkpoint: Path, folder: str) -> None:
    """Log an evaluation into run `run_id` under `folder`/ unless the run holds this very one.

    The run's tag `mcgru.evaluation.<folder>` records what was evaluated (checkpoint sha256 and
    test dataset file, whose name holds its hash): the same again logs nothing (the metrics would
    repeat in their history and MLflow's `log_table` would append the rows again); a different
    one (a continued run's new checkpoint, a rebuilt dataset) replaces the folder's artifacts and
    logs its metrics as the latest values.
    """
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
    tracking.log_evaluation(client, run_id, evaluation, dm.structure_table("test"), folder=folder,
                            records=dm.record_table("test"))
    client.set_tag(run_id, tag, fingerprint)
