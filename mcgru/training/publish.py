"""What a training logs after its fit, and `sync`, which logs later what it could not.

`finish` tests the best checkpoint on this one process and hands the run's final writes
(`FINAL_STEPS`: the test artifacts, the exported checkpoint, the MLflow model, the status) to
`mcgru.tracking.outbox.publish`, which retries them while a tracking server is away and keeps
what still fails in the run's outbox; `sync` (`mcgru sync RUN_ID`) makes the same writes again
from the run's checkpoint folder.
"""

from __future__ import annotations

import functools
import math
import sys
import time
import warnings
from pathlib import Path

from lightning.pytorch.callbacks import ModelCheckpoint
from mlflow.exceptions import MlflowException

from mcgru import tracking
from mcgru.config import Config, TrackingConfig, validate
from mcgru.evaluation import calibrate_on_validation, evaluate
from mcgru.evaluation.metrics import VAL_LOSS
from mcgru.platform import masking
from mcgru.prediction import serving
from mcgru.surrogate import checkpoints
from mcgru.surrogate.module import STOP_REASON_TAG
from mcgru.tracking import outbox
from mcgru.training.setup import Setup, datamodule

TEST_STEP, CHECKPOINT_STEP, MODEL_STEP, STATUS_STEP = (
    "artifacts test/ (table, figures, predictions)", f"artifact {tracking.CHECKPOINT_ARTIFACT}",
    "the MLflow model (logged and registered)", "status FINISHED")
FINAL_STEPS = (TEST_STEP, CHECKPOINT_STEP, MODEL_STEP, STATUS_STEP)
"""A run's writes after its test, in order (its metrics go first), as `mcgru.tracking.outbox.Outbox` names them."""


def finish(made: Setup, run_id: str, log_checkpoint: bool) -> dict:
    """Test the best checkpoint on this one process and log the results to the run, after what
    the fit's logger did not send (its outbox; its memory, where that file could not be
    written); the metrics and ``run_id``.

    Raises:
        FloatingPointError: the fit wrote no best checkpoint (the loss was never finite).
        OSError: a local file could not be written (best.pt, a figure): the run is marked FAILED.
    """
    try:
        return _finish(made, run_id, log_checkpoint)
    except OSError as err:  # a local file (best.pt, a figure); the run's writes say what failed themselves
        if isinstance(err, ConnectionError):
            raise
        mark_stopped(made.store.client(), run_id, "FAILED")
        raise write_failed(err, run_id) from None


def _finish(made: Setup, run_id: str, log_checkpoint: bool) -> dict:
    config, store, checkpoint = made.config, made.store, made.best
    client = store.client()
    reason = stop_reason(client, run_id, checkpoint.dirpath)
    best = _best_checkpoint(checkpoint)
    if best is None:
        mark_stopped(client, run_id, "FAILED")
        raise FloatingPointError(reason or f"run {run_id} wrote no best checkpoint")
    if reason:
        warnings.warn(reason, RuntimeWarning, stacklevel=4)
    module = checkpoints.load_module(best)
    test_dm = datamodule(config, scalers=module.scalers)
    module.calibration = calibrated_band(module, config, test_dm)
    evaluation = evaluate(module, test_dm, accelerator=config.trainer.accelerator)
    content = checkpoints.read(best)
    # min val/loss (inf: none finite)
    best_score = float(content["callbacks"][checkpoint.state_key]["best_model_score"])
    metrics = {VAL_LOSS: best_score if math.isfinite(best_score) else math.nan, **evaluation.metrics,
               "best_epoch": float(content["epoch"])}
    folder = Path(checkpoint.dirpath)
    if log_checkpoint:
        checkpoints.export(best, exported_checkpoint(folder), metrics, module.calibration)
    pending = outbox.Outbox.load(folder) or outbox.Outbox(run_id, store.tracking_uri)
    if not (pending.metrics or pending.tags):
        pending.metrics, pending.tags = made.trainer.logger.pending()  # ddp_spawn: this copy never sent any: none
    timestamp = int(time.time() * 1000)
    pending.metrics += [outbox.metric_entry(key, value, 0, timestamp) for key, value in evaluation.metrics.items()]
    pending.steps = [step for step in FINAL_STEPS if log_checkpoint or step not in (CHECKPOINT_STEP, MODEL_STEP)]
    pending.predictions = log_checkpoint
    _publish(store, pending, folder, config.tracking.server_wait_s, _Results(module, test_dm, evaluation))
    return {**metrics, "run_id": run_id}


def calibrated_band(module, config: Config, dm=None, accelerator: str | None = None):
    """``module``'s band (`mcgru.evaluation.intervals.Calibration`) calibrated on the validation
    structures of ``config``'s dataset (``dm``: its datamodule, if made already) at the level and
    method of ``config.intervals``, on ``accelerator`` (default: the config's)."""
    dm = dm if dm is not None else datamodule(config, scalers=module.scalers)
    return calibrate_on_validation(module, dm, level=config.intervals.level, method=config.intervals.method,
                                   accelerator=accelerator or config.trainer.accelerator)


def write_failed(err: OSError, run_id: str) -> OSError:
    """A failed file write (named by `checkpoints.save`) in one line, with the run's state and
    how to go on."""
    what = f"{err.strerror}: {err.filename}" if err.filename and err.strerror else (err.strerror or str(err))
    return OSError(f"{what}; run {run_id} is marked FAILED: once the folder takes files again, continue "
                   f"it with --resume {run_id}")


def stop_reason(client, run_id: str, folder) -> str | None:
    """The run's `STOP_REASON_TAG`: from its outbox if the server has not taken it, else the server's."""
    pending = outbox.Outbox.load(folder)
    if pending is not None and STOP_REASON_TAG in pending.tags:
        return pending.tags[STOP_REASON_TAG]
    try:
        return client.get_run(run_id).data.tags.get(STOP_REASON_TAG)
    except MlflowException:  # the server away: the tag was sent (it would be in the outbox otherwise)
        return None


def mark_stopped(client, run_id: str, status: str) -> None:
    """Mark a stopped run (one attempt, with MLflow's own retries: the error goes on regardless)."""
    try:
        client.set_terminated(run_id, status)
    except (MlflowException, OSError) as err:
        print(f"run {run_id} could not be marked {status}: {outbox.first_line(err)}", file=sys.stderr)


def exported_checkpoint(folder: str | Path) -> Path:
    """The run's exported checkpoint in its local checkpoint folder (tag
    `tracking.TAG_CHECKPOINT_DIR`), named as its artifact `tracking.CHECKPOINT_ARTIFACT`: best.pt."""
    return Path(folder) / Path(tracking.CHECKPOINT_ARTIFACT).name


def _best_checkpoint(checkpoint: ModelCheckpoint) -> Path | None:
    if checkpoint.best_model_path and Path(checkpoint.best_model_path).is_file():
        return Path(checkpoint.best_model_path)
    found = sorted(Path(checkpoint.dirpath).glob("best-*.ckpt"), key=lambda p: p.stat().st_mtime)
    return found[-1] if found else None


class _Results:
    """What the final steps log, made when a step needs it: the best checkpoint's module, its
    test datamodule (set up) and its evaluation (`sync` makes them again from the checkpoint)."""

    def __init__(self, module=None, dm=None, evaluation=None, *, folder: Path | None = None):
        self._module, self._dm, self._evaluation, self.folder = module, dm, evaluation, folder

    @functools.cached_property
    def module(self):
        return self._module if self._module is not None else checkpoints.load_module(_checkpoint_in(self.folder))

    @functools.cached_property
    def config(self) -> Config:
        return validate(self.module.hparams.config)

    @functools.cached_property
    def dm(self):
        if self._dm is not None:
            return self._dm
        dm = datamodule(self.config, scalers=self.module.scalers)
        dm.prepare_data()
        dm.setup("test")
        return dm

    @functools.cached_property
    def evaluation(self):
        if self._evaluation is not None:
            return self._evaluation
        return evaluate(self.module, self.dm, accelerator=self.config.trainer.accelerator)


def _checkpoint_in(folder: Path) -> Path:
    """The exported ``best.pt`` of a run's checkpoint folder, else its best Lightning checkpoint."""
    exported = exported_checkpoint(folder)
    found = [exported] if exported.is_file() else sorted(folder.glob("best-*.ckpt"), key=lambda p: p.stat().st_mtime)
    if not found:
        raise ValueError(f"{folder} holds no checkpoint (best.pt or best-*.ckpt) of the run")
    return found[-1]


def _publish(store, pending: outbox.Outbox, folder: Path, wait_s: float, results: _Results) -> bool:
    """Log ``pending`` to its run (`outbox.publish`), its final steps made from ``results``;
    whether everything is logged."""
    client, run_id = store.client(), pending.run_id
    exported = exported_checkpoint(folder)
    steps = {
        TEST_STEP: lambda: (tracking.delete_artifacts(client, run_id, "test"),  # a continued run's are replaced
                            tracking.log_evaluation_artifacts(
                                client, run_id, results.evaluation, results.dm.structure_table("test"),
                                predictions=pending.predictions, records=results.dm.record_table("test"))),
        CHECKPOINT_STEP: lambda: client.log_artifact(run_id, str(exported),
                                                     Path(tracking.CHECKPOINT_ARTIFACT).parent.as_posix()),
        MODEL_STEP: lambda: serving.log_model(client, run_id, exported, results.dm),  # pyfunc model, registered
        STATUS_STEP: lambda: (client.delete_tag(run_id, tracking.TAG_PENDING)
                              if tracking.TAG_PENDING in client.get_run(run_id).data.tags else None,
                              client.set_terminated(run_id, "FINISHED")),
    }
    return outbox.publish(client, pending, folder, steps, tracking_uri=store.tracking_uri, wait_s=wait_s)


def sync(run_id: str, checkpoint_root: str | Path | None = None, *, tracking_uri: str | None = None,
         wait_s: float | None = None) -> bool:
    """Log what run ``run_id`` could not (its outbox, `mcgru.tracking.outbox`), from its checkpoint
    folder ``<checkpoint_root>/<run_id>`` (default: the store's, `tracking.Store`); the test
    artifacts and the model are made again from the run's best checkpoint, as at the end of its
    training.

    Args:
        run_id: the MLflow run id of the training whose outbox is logged.
        checkpoint_root: the folder of the trainings' checkpoint folders (default: the store's
            ``checkpoint_dir``, `tracking.Store`).
        tracking_uri: the store, if it moved (default: the one the outbox names).
        wait_s: how long to retry a server that does not answer (default: the run's
            ``tracking.server_wait_s``).

    Returns:
        Whether everything is logged now (else the message says what is not, as `train` does).

    Raises:
        ValueError: no such folder, or nothing to log there, or the outbox's store has masked
            credentials and ``tracking_uri`` is not given.
    """
    root = Path(checkpoint_root) if checkpoint_root is not None else tracking.Store.of(tracking_uri).checkpoint_dir
    folder = root / run_id
    pending = outbox.Outbox.load(folder)
    if pending is None:
        where = "no such folder" if not folder.is_dir() else f"no {outbox.OUTBOX_FILE} in it"
        raise ValueError(f"run {run_id}: nothing to log from {folder} ({where}; --checkpoint-dir names "
                         "the folder of the training's checkpoints)")
    if tracking_uri is None and masking.MASK in pending.tracking_uri:
        raise ValueError(f"run {run_id}: its outbox names the store with its credentials masked "
                         f"({pending.tracking_uri}); give it again: --tracking-uri URI")
    pending.tracking_uri = tracking_uri or pending.tracking_uri
    results = _Results(folder=folder)
    wait_s = results.config.tracking.server_wait_s if wait_s is None else wait_s
    store = tracking.Store.from_config(TrackingConfig(tracking_uri=pending.tracking_uri, checkpoint_dir=str(root)))
    return _publish(store, pending, folder, wait_s, results)
